//! The control loop: the fixed-rate thread and its timing ([`rt`]).

pub mod branch_check;
pub mod bus_tap;
pub mod command;
pub mod config;
pub mod cycle;
pub mod daemon;
pub mod handle;
pub mod joint_move;
pub mod master_lock;
pub mod rt;
pub mod safety;
pub mod tip_path;
