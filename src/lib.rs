//! `cannula`: the real-time actuation controller for a concentric-tube ("active cannula") robot.
//!
//! Layout, one module per concern:
//! - [`config`]: the robot description (TOML), validated with errors that name the key.
//! - [`kinematics`]: the paper's energy model for n tubes, equilibrium, forward and inverse
//!   kinematics, Jacobian, strain and elastic-stability limits. Pure functions, no I/O.
//! - [`calibration`]: fitting the model to measured tip positions (`cannula calibrate`).
//! - [`can`]: the frame-level bus and its backends (SocketCAN, in-process, UDP multicast).
//! - [`canopen`]: CiA 301 master and slave protocol logic, sans-IO.
//! - [`drives`]: the CANopen master of a bus of CiA 402 drives (bring-up, cyclic CSP exchange).
//! - [`cia402`]: the CiA 402 drive profile (state machine, modes, axis units), sans-IO.
//! - [`sim`]: simulated CiA 402 drives for tests and the built-in simulator.
//! - [`record`]: MCAP recording of runs (writer thread, loop-side rings) and crash recovery.
//! - [`server`]: the operator interface (JSON lines over a Unix socket and loopback TCP).
//! - [`review`]: post-run review of a recording (summary, plots, HTML report, CSV export).
//! - [`cli`]: the subcommands' implementations behind the thin `cannula` binary.

pub mod calibration;
pub mod can;
pub mod canopen;
pub mod cia402;
pub mod cli;
pub mod config;
pub mod control;
pub mod drives;
pub mod kinematics;
pub mod record;
pub mod review;
pub mod server;
pub mod sim;
