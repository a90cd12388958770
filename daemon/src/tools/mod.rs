//! Offline tools: plan files and the planner, the simulator, the parameter tuner, run reports
//! and the SVG figures they draw, and the paper's figures they are compared with.

pub(crate) mod paper;
pub(crate) mod plan_file;
pub(crate) mod prm;
pub mod report;
pub(crate) mod simulate;
pub(crate) mod svg;
pub(crate) mod tune;
