//! One robot over one serial link: the hilare link session, the stock-firmware driver, the
//! emulated robots behind a pty, and the reconnect policy they share.

pub(crate) mod clock;
pub mod emulate;
pub mod link;
pub(crate) mod reconnect;
pub mod session;
pub mod session_sim;
pub(crate) mod stock;
