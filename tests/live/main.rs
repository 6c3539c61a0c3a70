//! The live server: a real Foxglove WebSocket client against `qube run --realtime --live`, and
//! the shipped Foxglove layout against the channels.

mod foxglove;
mod layout;
