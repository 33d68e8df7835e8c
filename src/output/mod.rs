//! Output
