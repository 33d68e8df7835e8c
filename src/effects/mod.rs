//! Effects
