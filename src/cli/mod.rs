//! Implementations of the `cannula` subcommands; `src/main.rs` only parses and dispatches.

pub mod can;
pub mod kin;
pub mod sim;
