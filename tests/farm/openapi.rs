//! The checked-in `api/openapi.yaml` must be the document the code
//! generates. To rewrite it after an API change:
//! `PORTALFARM_REGENERATE_OPENAPI=1 cargo test --test farm openapi::`.

use std::path::Path;

#[test]
fn openapi_yaml_is_current() {
    let generated = portalfarm::farm::coordinator::openapi::yaml().expect("document renders");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("api/openapi.yaml");
    if std::env::var_os("PORTALFARM_REGENERATE_OPENAPI").is_some() {
        std::fs::write(&path, &generated).expect("write api/openapi.yaml");
    }
    let checked_in = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        checked_in == generated,
        "api/openapi.yaml is stale; run PORTALFARM_REGENERATE_OPENAPI=1 cargo test --test farm openapi::"
    );
    for needle in [
        "/v1/jobs:",
        "/v1/jobs/{id}/image:",
        "/v1/jobs/{id}/events:",
        "/v1/worker/lease:",
        "/v1/worker/leases/{id}/result:",
        "application/octet-stream",
        "- worker",
        "- jobs",
    ] {
        assert!(generated.contains(needle), "document lacks {needle}");
    }
    // Doc comments become the API's descriptions: a rustdoc link there
    // reads as `[`crate::...`]` to the API's users.
    let links: Vec<&str> = generated.lines().filter(|l| l.contains("[`")).collect();
    assert!(
        links.is_empty(),
        "rustdoc links in the document: {links:#?}"
    );
}
