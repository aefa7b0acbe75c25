//! Every file in `router-config/` loads as a `zenoh::Config`.

#[test]
fn every_router_config_file_loads() {
    let dir = avery_mesh::router_config_dir();
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "json5") {
            avery_mesh::load_config(&path).unwrap_or_else(|e| panic!("{e}"));
            n += 1;
        }
    }
    assert!(n >= 6, "expected the six deployment configurations in {}", dir.display());
}

#[test]
fn a_broken_file_is_a_clear_error() {
    let dir = std::env::temp_dir().join(format!("avery-mesh-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("bad.json5");
    std::fs::write(&p, "{ mode: \"sideways\" }").unwrap();
    let err = avery_mesh::load_config(&p).unwrap_err().to_string();
    assert!(err.contains("bad.json5"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
