//! Tools on a finished run: [`falsify`] (the guarantee checked through the simulator),
//! [`simulate`] (one closed loop), [`plot`] (figures), [`compare`] (winning domains side by side).
//! They read a run's outputs and never change them. [`simcheck`] checks a simulator on the bus
//! against the protocol; it needs no run.

pub mod compare;
pub mod falsify;
pub mod plot;
pub mod simcheck;
pub mod simulate;
