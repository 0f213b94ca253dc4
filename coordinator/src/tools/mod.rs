//! Tools on a finished run: [`falsify`] (the guarantee checked through the simulator),
//! [`simulate`] (one closed loop), [`plot`] (figures), [`compare`] (winning domains side by side).
//! They read a run's outputs and never change them.

pub mod compare;
pub mod falsify;
pub mod plot;
pub mod simulate;
