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
    assert!(
        n >= 6,
        "expected the six deployment configurations in {}",
        dir.display()
    );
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

#[test]
fn the_shipped_routers_are_generated_from_fleet_json() {
    let dir = avery_mesh::router_config_dir();
    let fleet =
        avery_mesh::acl::Fleet::load(&dir.join("fleet.json")).unwrap_or_else(|e| panic!("{e}"));
    assert!(
        fleet.routers.len() >= 3,
        "the loopback, cloud and ground-station routers"
    );
    for router in &fleet.routers {
        let path = dir.join(&router.file);
        let shipped =
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(
            shipped == fleet.router_file(router),
            "{} differs from what router-config/fleet.json gives: run `avery router-config generate`",
            path.display()
        );
        let config = avery_mesh::load_config(&path).unwrap();
        assert_eq!(
            config
                .get_json("access_control/default_permission")
                .unwrap(),
            "\"deny\""
        );
        assert_eq!(
            config.get_json("transport/link/tls/enable_mtls").unwrap(),
            "true"
        );
        for endpoint in
            serde_json::from_str::<Vec<String>>(&config.get_json("listen/endpoints").unwrap())
                .unwrap()
        {
            assert!(
                endpoint.starts_with("tls/") && !endpoint.contains("0.0.0.0"),
                "{}: listens on {endpoint}",
                path.display()
            );
        }
    }
}

#[test]
fn plain_tcp_is_refused_under_tls_and_tls_under_insecure() {
    use avery_mesh::Transport;
    let dir = tempfile::tempdir().unwrap();
    let pki = avery_pki::Pki::init(
        dir.path(),
        &[avery_pki::Request::new(avery_pki::Role::Uav, "uav-1")],
    )
    .unwrap();
    let tls = Transport::Tls(pki.identity("uav-1").unwrap());
    let err = avery_mesh::client_config(&["tcp/127.0.0.1:7447".into()], &tls)
        .unwrap_err()
        .to_string();
    assert!(err.contains("--insecure"), "{err}");
    assert!(
        avery_mesh::client_config(&["tls/127.0.0.1:7447".into()], &Transport::InsecureTcp).is_err()
    );
    avery_mesh::client_config(&["tls/127.0.0.1:7447".into()], &tls).unwrap();
    let shipped =
        avery_mesh::load_config(&avery_mesh::router_config_dir().join("agent-client.json5"))
            .unwrap();
    let mut plain = shipped.clone();
    plain
        .set("connect/endpoints", r#"["tcp/127.0.0.1:7447"]"#)
        .unwrap();
    assert!(
        tls.apply(&mut plain).is_err(),
        "a file's tcp/ endpoint is refused too"
    );
}
