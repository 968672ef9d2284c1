//! One module per `apr` subcommand.

pub mod aggregate;
pub mod bench;
pub mod convert;
pub mod convert_nuscenes;
pub mod demo;
pub mod distill;
pub mod eval;
pub mod features;
pub mod info;
pub mod register;
pub mod synth;
pub mod train;
pub mod view;
