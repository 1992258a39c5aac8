//! The parts of the rerun 0.36 SDK that gam logs with, under one name.
//!
//! gam depends on `re_sdk` and `re_sdk_types` (what the `rerun` crate re-exports as its
//! SDK) rather than on `rerun` itself: `rerun` always links its data-platform client
//! (OAuth, an HTTP client with a TLS stack of its own, AWS-LC built from C), which writing
//! and reading `.rrd` files and streaming to a viewer do not need, and which made up a
//! large part of a cold build.

pub use re_sdk::*;
pub use re_sdk_types::archetypes::*;
pub use re_sdk_types::components;
pub use re_sdk_types::components::{Color, TextLogLevel};
pub use re_sdk_types::datatypes::Quaternion;
