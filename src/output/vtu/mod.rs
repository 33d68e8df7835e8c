//! VTK XML UnstructuredGrid (`.vtu`) frames of particles.
//!
//! Each particle is one point (always 3 coordinates; `z = 0` in 2D) and one `VTK_VERTEX` cell.
//! Arrays are written `format="binary"`: little-endian values preceded by a `UInt64` byte
//! count, base64-encoded inline as one stream, as VTK's own writer does without compression.
//! [`read_vtu`] reads these files back (and uncompressed `binary`/`ascii` files of other
//! writers); it does not read compressed or appended data.
//!
//! * [`writer`]: [`write_vtu`] and [`VtuWriter`] (buffers reused from frame to frame).
//! * [`reader`]: [`read_vtu`], which reads frames back.
//! * [`parallel`]: `.pvtu` frames of several MPI ranks, [`write_pvtu`] and [`read_pvtu`];
//!   [`read_frame`] reads either kind.

pub mod parallel;
pub mod reader;
pub mod writer;

pub use parallel::{read_frame, read_pvtu, write_pvtu};
pub use reader::{read_vtu, FieldData, VtuData, VtuField};
pub use writer::{write_vtu, FieldValues, PointField, VtuWriter};
