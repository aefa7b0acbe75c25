//! Whether a test may make network namespaces: root may (CI's machines are); elsewhere set
//! `AVERY_SKIP_KERNEL_TESTS=1` to leave such tests out on purpose.

/// True as root; false (with a line saying so) when not root and the skip is set; otherwise
/// fails `what`, so a test is never left out by accident.
pub fn may_make_namespaces(what: &str) -> bool {
    let root = std::fs::read_to_string("/proc/self/status")
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("Uid:"))
        .and_then(|l| l.split_whitespace().nth(1))
        == Some("0");
    if !root && std::env::var_os("AVERY_SKIP_KERNEL_TESTS").is_some() {
        eprintln!("not root and AVERY_SKIP_KERNEL_TESTS is set: {what} is skipped");
        return false;
    }
    assert!(
        root,
        "{what} needs root (or AVERY_SKIP_KERNEL_TESTS=1 to skip it)"
    );
    true
}
