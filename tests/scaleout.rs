//! Scale-out: two replicas of the real binary on loopback share one PostgreSQL database (registry
//! and job queue) and one S3-compatible bucket (checkpoints and recordings). The servers are real:
//! `.ci/run` starts them with `scripts/scaleout-services.sh` and exports
//! `PHASESHIFT_TEST_POSTGRES_URL` (an admin URL; each run creates its own database) and
//! `PHASESHIFT_TEST_S3_ENDPOINT` (each run creates its own bucket). Without them the test says so
//! and passes, unless `PHASESHIFT_REQUIRE_SCALEOUT=1` (CI) makes that a failure.
//!
//! What it shows: a shipped checkpoint imported by both replicas at once is registered once; a
//! site registered on one replica is predicted on the other; ten jobs submitted across both run
//! exactly once each; `kill -9` of the replica running a fine-tune moves the job to the other
//! within the lease, which resumes it from the epoch mirrored in the bucket and finishes it, and
//! nothing registered is lost; a corrupted object in the
//! bucket is refused on load with an error naming it, while a replica holding a verified copy
//! keeps serving.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::Server;
use serde_json::json;

const LEASE_S: u64 = 3;

struct Services {
    database_url: String,
    s3_endpoint: String,
    bucket: String,
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

/// A fresh database and bucket on the servers named by the environment, or `None` (skip).
fn services() -> Option<Services> {
    let (Ok(admin), Ok(s3_endpoint)) = (std::env::var("PHASESHIFT_TEST_POSTGRES_URL"), std::env::var("PHASESHIFT_TEST_S3_ENDPOINT")) else {
        assert!(
            std::env::var("PHASESHIFT_REQUIRE_SCALEOUT").as_deref() != Ok("1"),
            "PHASESHIFT_REQUIRE_SCALEOUT=1 but PHASESHIFT_TEST_POSTGRES_URL / PHASESHIFT_TEST_S3_ENDPOINT are not set"
        );
        eprintln!("skipped: no PostgreSQL / S3 servers (run scripts/scaleout-services.sh and export its URLs)");
        return None;
    };
    let suffix = format!("{:x}{:08x}", std::process::id(), rand::random::<u32>());
    let database = format!("phaseshift_test_{suffix}");
    runtime().block_on(async {
        use sqlx::Executor;
        let admin_pool = sqlx::postgres::PgPool::connect(&admin).await.expect("the test PostgreSQL server answers");
        admin_pool.execute(sqlx::AssertSqlSafe(format!("CREATE DATABASE {database}"))).await.unwrap();
    });
    let (base, _) = admin.rsplit_once('/').expect("the admin URL names a database");
    let bucket = format!("phaseshift-test-{suffix}");
    let addr = s3_endpoint.trim_start_matches("http://").trim_end_matches('/').parse().expect("the S3 endpoint is http://HOST:PORT");
    let created = common::http(addr, "PUT", &format!("/{bucket}"), &[], Some(b"")).expect("the S3 server answers");
    assert_eq!(created.status, 200, "creating the bucket: {}", created.text());
    Some(Services { database_url: format!("{base}/{database}"), s3_endpoint, bucket })
}

fn aws_env(services: &Services) -> Vec<(&'static str, String)> {
    vec![
        ("AWS_ENDPOINT", services.s3_endpoint.clone()),
        ("AWS_ALLOW_HTTP", "true".into()),
        ("AWS_ACCESS_KEY_ID", "test".into()),
        ("AWS_SECRET_ACCESS_KEY", "test".into()),
        ("AWS_REGION", "us-east-1".into()),
    ]
}

/// Replica `id` on its own data directory, sharing the database and the bucket.
/// A replica on the shared database and bucket, with `extra` serve arguments.
fn replica_with(services: &Services, id: &str, data: &Path, models: &Path, extra: &[&str]) -> Server {
    let env = aws_env(services);
    let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
    let store = format!("s3://{}/registry", services.bucket);
    let lease = LEASE_S.to_string();
    let args = [
        "--database-url",
        &services.database_url,
        "--object-store-url",
        &store,
        "--replica-id",
        id,
        "--job-lease-s",
        &lease,
        "--job-poll-ms",
        "200",
    ];
    let args: Vec<&str> = args.iter().chain(extra).copied().collect();
    Server::start_with_env(data, models, &args, &env)
}

fn replica(services: &Services, id: &str, data: &Path, models: &Path) -> Server {
    replica_with(services, id, data, models, &[])
}

fn wait_state(server: &Server, job: &str, wanted: &str, limit: Duration) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        let record = server.get(&format!("/v1/jobs/{job}")).json();
        if record["state"] == wanted {
            return record;
        }
        assert!(t0.elapsed() < limit, "job {job} not {wanted} after {limit:?}: {record}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn two_replicas_share_sites_jobs_and_checkpoints_and_survive_kill_9() {
    let Some(services) = services() else { return };
    let models = tempfile::tempdir().unwrap();
    common::ship_untrained(models.path(), "pooled-untrained");
    let (data_a, data_b, data_c) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());

    // Both replicas start at once and import the shipped checkpoint: it is registered once.
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| replica(&services, "replica-a", data_a.path(), models.path()));
        let b = s.spawn(|| replica(&services, "replica-b", data_b.path(), models.path()));
        (a.join().unwrap(), b.join().unwrap())
    });
    let mut replicas = vec![("replica-a", a), ("replica-b", b)];
    for (_, r) in &replicas {
        assert_eq!(r.get("/ready").status, 200, "{}", r.get("/ready").text());
        let checkpoints = common::learned_checkpoints(&r.get("/v1/checkpoints").json());
        assert_eq!(checkpoints.len(), 1, "{checkpoints:?}");
        assert_eq!(checkpoints[0]["weights_sha256"].as_str().unwrap().len(), 64, "{checkpoints:?}");
    }

    // A site registered on one replica is predicted on the other.
    let (a, b) = (&replicas[0].1, &replicas[1].1);
    assert_eq!(a.post("/v1/sites", &json!({"site_id": common::LANE_SITE, "geometry": common::lane_geometry()})).status, 201);
    let predicted = b.post("/v1/predict", &common::lane_predict_request());
    assert_eq!(predicted.status, 200, "{}", predicted.text());
    assert_eq!(predicted.json()["served_by"]["checkpoint_id"], "pooled-untrained");

    // A site registered from tracks on one replica: its recording is in the bucket, so the
    // induction job runs wherever it is claimed.
    let mut recording = phaseshift::benchmark::fixture::four_leg(8, 40.0, 1.1, [40.0, 90.0], (1, 2), 2).recording;
    recording.site_id = "big".into();
    let r = b.post("/v1/sites", &json!({"site_id": "big", "recording": serde_json::to_value(&recording).unwrap()}));
    assert_eq!(r.status, 202, "{}", r.text());
    let induced = a.wait_job(r.json()["job"]["id"].as_str().unwrap(), Duration::from_secs(300));
    assert_eq!(induced["state"], "succeeded", "{induced}");
    assert_eq!(a.get("/v1/sites/big").json()["status"], "ready");

    // Ten jobs submitted across both replicas: each is claimed and run exactly once.
    let ids: Vec<String> = (0..10)
        .map(|k| {
            let r = [a, b][k % 2].post("/v1/jobs", &json!({"kind": "reroute", "params": {"site_id": common::LANE_SITE}}));
            assert_eq!(r.status, 202, "{}", r.text());
            r.json()["id"].as_str().unwrap().to_string()
        })
        .collect();
    let mut ran_on = std::collections::BTreeMap::<String, usize>::new();
    for (k, id) in ids.iter().enumerate() {
        let job = [b, a][k % 2].wait_job(id, Duration::from_secs(60));
        assert_eq!(job["state"], "succeeded", "{job}");
        assert_eq!(job["attempts"], 1, "run more than once: {job}");
        *ran_on.entry(job["worker_id"].as_str().unwrap().to_string()).or_default() += 1;
    }
    assert!(ran_on.keys().all(|w| w == "replica-a" || w == "replica-b"), "{ran_on:?}");
    eprintln!("ten jobs ran once each: {ran_on:?}");

    // kill -9 of the replica running a fine-tune: the other takes it over within the lease and
    // finishes it.
    let params = json!({"site_id": "big", "windows": 64, "validation_windows": 32, "max_epochs": 30, "patience_epochs": 30});
    let r = a.post("/v1/jobs", &json!({"kind": "fine_tune", "params": params}));
    assert_eq!(r.status, 202, "{}", r.text());
    let tune = r.json()["id"].as_str().unwrap().to_string();
    let running = wait_state(a, &tune, "running", Duration::from_secs(60));
    let victim = running["worker_id"].as_str().unwrap().to_string();
    // Kill it once an epoch is mirrored in the bucket, so the takeover can resume from it.
    let manifest = format!("registry/runs/{tune}/latest");
    let t0 = Instant::now();
    while object(&services, &manifest).is_none() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no epoch of the fine-tune was mirrored");
        std::thread::sleep(Duration::from_millis(50));
    }
    let victim_index = replicas.iter().position(|(id, _)| *id == victim).unwrap();
    let (survivor_id, _) = replicas[1 - victim_index];
    replicas[victim_index].1.kill9();
    let killed_at = Instant::now();
    let survivor = &replicas[1 - victim_index].1;
    let t0 = Instant::now();
    let taken = loop {
        let job = survivor.get(&format!("/v1/jobs/{tune}")).json();
        if job["worker_id"] == survivor_id || job["state"] != "running" {
            break job;
        }
        assert!(t0.elapsed() < Duration::from_secs(LEASE_S + 10), "not taken over within the lease: {job}");
        std::thread::sleep(Duration::from_millis(50));
    };
    let takeover_s = killed_at.elapsed().as_secs_f64();
    eprintln!("fine-tune taken over by {survivor_id} {takeover_s:.1} s after kill -9 of {victim} (lease {LEASE_S} s)");
    assert!(taken["error"].as_str().unwrap().contains(&format!("taken over by {survivor_id}")), "{taken}");
    let job = survivor.wait_job(&tune, Duration::from_secs(300));
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!((job["attempts"].as_i64(), job["worker_id"].as_str()), (Some(2), Some(survivor_id)), "{job}");
    assert!(job["result"]["resumed_from_epoch"].as_u64().unwrap() >= 1, "the takeover did not resume the mirrored run: {job}");
    assert!(object(&services, &manifest).is_none(), "the mirrored run is removed when the job ends");
    eprintln!("the takeover resumed from epoch {}", job["result"]["resumed_from_epoch"]);
    let specialist = job["result"]["checkpoint_id"].as_str().unwrap().to_string();

    // Nothing is lost: a new replica on an empty data directory sees every site, checkpoint and job.
    // No gRPC listener: its health mirror checks readiness every few seconds, which loads the
    // pooled checkpoint, and this replica must not have loaded it before the corruption below.
    let fresh = replica_with(&services, "replica-c", data_c.path(), models.path(), &["--no-grpc"]);
    assert_eq!(fresh.get("/v1/sites/big").json()["status"], "ready");
    assert_eq!(fresh.get(&format!("/v1/sites/{}", common::LANE_SITE)).json()["status"], "ready");
    let checkpoints = fresh.get("/v1/checkpoints").json();
    let names: Vec<&str> = checkpoints.as_array().unwrap().iter().map(|c| c["id"].as_str().unwrap()).collect();
    assert!(names.contains(&"pooled-untrained") && names.contains(&specialist.as_str()), "{names:?}");
    // The survivor's re-route after registering the specialist is what every replica serves from.
    let routing = fresh.get("/v1/sites/big/routing").json();
    for d in routing["decisions"].as_array().unwrap() {
        assert!(d["candidates"].as_array().unwrap().iter().any(|c| c["checkpoint_id"] == specialist.as_str()), "{d}");
    }
    for id in ids.iter().chain([&tune]) {
        assert_eq!(fresh.get(&format!("/v1/jobs/{id}")).json()["state"], "succeeded");
    }

    // A corrupted object in the bucket is refused on load, naming it; the survivor, which loaded
    // a verified copy before, keeps serving.
    let pooled = checkpoints.as_array().unwrap().iter().find(|c| c["id"] == "pooled-untrained").unwrap();
    let key = format!("registry/checkpoints/pooled-untrained/{}.safetensors", pooled["weights_sha256"].as_str().unwrap());
    corrupt_object(&services, &key);
    let refused = fresh.post("/v1/predict", &common::lane_predict_request());
    assert_eq!(refused.status, 503, "{}", refused.text());
    let message = refused.json()["error"]["message"].as_str().unwrap().to_string();
    assert!(message.contains("SHA-256") && message.contains("refusing") && message.contains("pooled-untrained"), "{message}");
    eprintln!("corrupted object refused: {message}");
    let still = survivor.post("/v1/predict", &common::lane_predict_request());
    assert_eq!(still.status, 200, "{}", still.text());
}

/// The test bucket, as the replicas see it.
fn bucket(services: &Services) -> object_store::aws::AmazonS3 {
    let mut builder = object_store::aws::AmazonS3Builder::new().with_bucket_name(&services.bucket);
    for (k, v) in aws_env(services) {
        builder = builder.with_config(k.to_ascii_lowercase().parse().unwrap(), v);
    }
    builder.build().unwrap()
}

/// The bytes of object `key`, if it exists.
fn object(services: &Services, key: &str) -> Option<Vec<u8>> {
    use object_store::ObjectStoreExt;
    let store = bucket(services);
    runtime().block_on(async {
        match store.get(&object_store::path::Path::from(key)).await {
            Ok(got) => Some(got.bytes().await.unwrap().to_vec()),
            Err(object_store::Error::NotFound { .. }) => None,
            Err(e) => panic!("reading {key}: {e}"),
        }
    })
}

/// Overwrites object `key` of the test bucket with other bytes, as a faulty disk or a careless
/// operator would.
fn corrupt_object(services: &Services, key: &str) {
    use object_store::ObjectStoreExt;
    let store = bucket(services);
    runtime().block_on(async {
        let path = object_store::path::Path::from(key);
        let mut bytes = store.get(&path).await.expect("the object exists").bytes().await.unwrap().to_vec();
        let middle = bytes.len() / 2;
        bytes[middle] ^= 0xff;
        store.put(&path, bytes.into()).await.unwrap();
    });
}
