# PhaseShift on Kubernetes: two replicas behind a Service, on the agency's existing PostgreSQL
# (registry and job queue) and S3-compatible bucket (checkpoints and recordings).
#
#   kubectl create namespace phaseshift
#   kubectl -n phaseshift create secret generic phaseshift \
#     --from-literal=PHASESHIFT_DATABASE_URL='postgres://USER:PASS@HOST:5432/phaseshift' \
#     --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=... \
#     --from-literal=PHASESHIFT_API_KEYS=change-me
#   kubectl -n phaseshift apply -f docker/k8s/phaseshift.yaml
#
# Readiness is GET /ready (the registry, its object store and at least one model answer): a pod that
# loses its database leaves the Service until it is back. Liveness is GET /health (the process
# serves). Each pod's /data is an emptyDir: a cache of verified weights and resumable fine-tune runs;
# nothing a client stores lives there. A pod that dies mid-job loses its lease
# (--job-lease-s, 30 s) and another pod takes the job over.
apiVersion: v1
kind: ConfigMap
metadata:
  name: phaseshift
data:
  PHASESHIFT_OBJECT_STORE_URL: s3://phaseshift/registry
  AWS_REGION: us-east-1
  # For an S3-compatible store other than AWS, name its endpoint:
  # AWS_ENDPOINT: https://objects.example.org
  RUST_LOG: info
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: phaseshift
  labels: {app: phaseshift}
spec:
  replicas: 2
  selector:
    matchLabels: {app: phaseshift}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app: phaseshift}
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: phaseshift
          image: phaseshift:latest
          ports:
            - {name: http, containerPort: 8080}
          envFrom:
            - configMapRef: {name: phaseshift}
            - secretRef: {name: phaseshift}
          env:
            # Unique per live pod: the name the jobs it claims carry.
            - name: PHASESHIFT_REPLICA_ID
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
          readinessProbe:
            httpGet: {path: /ready, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /health, port: http}
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: cache, mountPath: /data}
      volumes:
        - name: cache
          emptyDir: {sizeLimit: 10Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: phaseshift
spec:
  selector: {app: phaseshift}
  ports:
    - {name: http, port: 80, targetPort: http}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: phaseshift
spec:
  minAvailable: 1
  selector:
    matchLabels: {app: phaseshift}
