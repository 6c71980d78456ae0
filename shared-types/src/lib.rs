//! Shared message types of the ballbot wheelchair-pushing pipeline.
//!
//! Every payload is `#[repr(C)]`, `ZeroCopySend` and made only of numbers, bools and arrays, so it
//! can live in iceoryx2 shared memory. Each carries an explicit, versioned iceoryx2 type name:
//! iceoryx2 only compares name, size and alignment when a port opens a service, so a same-size
//! layout change under an unchanged name would be misread silently. Bump the `/vN` suffix whenever
//! a layout changes.
//!
//! All quantities are SI; field names carry the unit (`_m`, `_rad`, `_n`, `_nm`, `_mps`, ...).

pub mod codec;
pub mod control;
pub mod fixed_str;
pub mod header;
pub mod messages;
pub mod registry;
pub mod topics;

pub use fixed_str::FixedStr;
pub use header::Header;
pub use messages::*;
pub use registry::{FieldInfo, Message, MessageVisitor, first_non_finite, json_schema, visit_type};
pub use topics::{Qos, Topic, TopicSpec};
