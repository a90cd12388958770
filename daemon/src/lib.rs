//! The hilare ground station behind the `hilare` command.
#![forbid(unsafe_code)]
#![warn(missing_docs)]

pub mod bench;
pub mod cli;
pub mod emulate;
pub mod link;
pub mod plan_file;
pub mod prm;
pub mod reconnect;
pub mod report;
pub mod serve;
pub mod session;
pub mod session_sim;
pub mod simulate;
pub mod stock;
pub mod svg;
pub mod tune;
