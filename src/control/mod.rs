//! The control loop: the fixed-rate thread and its timing ([`rt`]).
//!
//! [`vocabulary`] holds the loop's API types (operator commands, modes, motion kinds and
//! outcomes); the operator interface ([`crate::server`]) and the recording ([`crate::record`])
//! import them from here.

pub mod branch_check;
pub mod bus_tap;
pub mod command;
pub mod config;
pub mod cycle;
pub mod daemon;
pub mod fault_rules;
pub mod handle;
pub mod joint_move;
pub mod master_lock;
pub mod rt;
pub mod safety;
pub mod tip_path;
pub mod vocabulary;
