//! The control loop: the fixed-rate thread and its timing ([`rt`]).

pub mod joint_move;
pub mod rt;
pub mod safety;
pub mod tip_path;
