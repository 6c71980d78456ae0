//! Navigation on a known map.
