//! Offline tools: plan files and the planner, the simulator, the parameter tuner, run reports
//! and the SVG figures they draw, and the overhead-camera tracker.

pub mod plan_file;
pub mod prm;
pub mod report;
pub mod simulate;
pub mod svg;
pub mod track;
pub mod tune;
