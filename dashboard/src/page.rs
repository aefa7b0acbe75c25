//! The operator page: one self-contained HTML file (no CDN), served at `/`.

/// The page.
pub const INDEX_HTML: &str = include_str!("../assets/index.html");

/// The API's OpenAPI 3 document, served at `/api/openapi.json` (a test checks it lists every
/// route the server has, and nothing else).
pub const OPENAPI_JSON: &str = include_str!("../assets/openapi.json");

/// Every route of [`crate::router`], as OpenAPI spells it (kept in step by the test below).
#[cfg(test)]
const ROUTES: &[&str] = &[
    "/api/login",
    "/api/logout",
    "/api/session",
    "/api/intents",
    "/api/audit",
    "/api/classify",
    "/api/fleet",
    "/api/uavs/{id}",
    "/api/answers",
    "/api/answers/{id}/mask.png",
    "/api/answers/{id}/overlay.png",
    "/api/answers/{id}/preview.jpg",
    "/api/events",
    "/api/openapi.json",
];

#[cfg(test)]
mod tests {
    #[test]
    fn the_openapi_document_lists_exactly_the_routes() {
        let doc: serde_json::Value = serde_json::from_str(super::OPENAPI_JSON).expect("valid JSON");
        let mut paths: Vec<&str> = doc["paths"]
            .as_object()
            .expect("paths")
            .keys()
            .map(String::as_str)
            .collect();
        let mut routes = super::ROUTES.to_vec();
        paths.sort();
        routes.sort();
        assert_eq!(paths, routes);
        let api =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/src/api.rs")).unwrap();
        // Without whitespace, so a route rustfmt splits over lines still counts.
        let api: String = api.chars().filter(|c| !c.is_whitespace()).collect();
        let declared = api.matches(".route(\"/api/").count();
        assert_eq!(
            declared,
            routes.len(),
            "a route was added to api.rs without its OpenAPI entry"
        );
        for r in routes {
            assert!(
                api.contains(&format!(".route(\"{r}\"")),
                "{r} is in the document but not served"
            );
        }
    }
}
