//! The RoadRunner training job (paper Section III-E): reads a dataset snapshot from
//! `hindsight/`, trains the network of `roadrunner/` and writes a model artifact.

pub mod data;
pub mod optim;
pub mod train;
pub mod validate;
