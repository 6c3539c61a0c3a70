//! Campaigns of randomised closed-loop runs (`qube_campaign`): determinism, fault injection,
//! ride-through of transient faults, and the long done-when campaign (ignored). One test
//! binary for all of them, because each binary links the whole workspace.

#[path = "../common/mod.rs"]
mod common;

mod determinism;
mod faults;
mod full;
mod ride_through;
