//! The committed `openapi/openapi.json` is exactly what `phaseshift openapi` prints: a change to
//! the API surface must regenerate it (`cargo run --release -- openapi > openapi/openapi.json`).

#[test]
fn committed_openapi_matches_the_generated_spec() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_phaseshift")).arg("openapi").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let generated = String::from_utf8(out.stdout).unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        generated == committed,
        "openapi/openapi.json is stale: regenerate it with `cargo run --release -- openapi > openapi/openapi.json`"
    );
    let spec: serde_json::Value = serde_json::from_str(&generated).unwrap();
    for path in [
        "/v1/predict",
        "/v1/sites",
        "/v1/sites/{id}",
        "/v1/sites/{id}/routing",
        "/v1/sites/{id}/live",
        "/v1/sites/{id}/stream",
        "/v1/predictions/{id}/outcome",
        "/v1/checkpoints",
        "/v1/checkpoints/{id}",
        "/v1/jobs",
        "/v1/jobs/{id}",
        "/v1/jobs/{id}/cancel",
        "/health",
        "/ready",
        "/metrics",
        "/v2",
        "/v2/health/live",
        "/v2/health/ready",
        "/v2/models/{name}",
        "/v2/models/{name}/versions/{version}",
        "/v2/models/{name}/ready",
        "/v2/models/{name}/versions/{version}/ready",
        "/v2/models/{name}/infer",
        "/v2/models/{name}/versions/{version}/infer",
    ] {
        assert!(spec["paths"][path].is_object(), "{path} is missing from the spec");
    }
}
