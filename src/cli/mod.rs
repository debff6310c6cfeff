//! Implementations of the `cannula` subcommands; `src/main.rs` only parses and dispatches.

pub mod kin;
pub mod recover;
pub mod review;
pub mod sim;
