//! Robot description (TOML).
