//! The operator page: one self-contained HTML file (no CDN), served at `/`.

/// The page.
pub const INDEX_HTML: &str = include_str!("../assets/index.html");
