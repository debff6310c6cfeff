//! Implementations of the `cannula` subcommands; `src/main.rs` only parses and dispatches.

pub mod bench;
pub mod calibrate;
pub mod can;
pub mod ctl;
pub mod drives;
pub mod kin;
pub mod recover;
pub mod review;
pub mod run;
pub mod sim;
