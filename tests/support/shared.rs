//! Where the third-party reference data of `../shared` is found.
//!
//! Tests read it in place (it is never copied into the project). By default it
//! sits beside the checkout (`CARGO_MANIFEST_DIR/../shared`); `INTENTCAS_SHARED`
//! points elsewhere (CI sets it for a clone made away from the data). A test
//! whose data is absent skips with a message, unless `INTENTCAS_REQUIRE_SHARED`
//! is set, when it fails: a run meant to check against the data cannot then
//! pass by finding none.

use std::path::PathBuf;

/// `rel` under the shared folder when it exists; `None` (after saying so) when
/// it does not and the data is not required.
pub fn path(rel: &str) -> Option<PathBuf> {
    let root = std::env::var_os("INTENTCAS_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared")));
    let p = root.join(rel);
    if p.exists() {
        return Some(p);
    }
    assert!(
        std::env::var_os("INTENTCAS_REQUIRE_SHARED").is_none(),
        "{} is absent and INTENTCAS_REQUIRE_SHARED is set",
        p.display()
    );
    eprintln!("skipped: {} is absent", p.display());
    None
}
