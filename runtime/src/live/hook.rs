//! The loop's side of live steering: at the start of each tick, the validated requests queued
//! by the server are applied to the engine, and each is answered with a [`LiveEvent`] through
//! the telemetry (the log and the clients). Lock-free (the rtrb queue), allocation-free (the
//! alternative stabilisers are built before the run and only swapped), bounded per tick.

use super::command::{Command, LiveEvent, Request};
use crate::control::{Controller, Tuning};
use crate::rt::{CommandHook, Engine};
use crate::signal::Signal;
use crate::telemetry::Record;
use qube_plant::State;
use rtrb::Consumer;

/// At most this many requests are applied on one tick (the rest wait for the next).
pub const MAX_PER_TICK: usize = 8;

/// The [`CommandHook`] of a live run.
pub struct SteeringHook {
    rx: Consumer<Request>,
    /// The scenario's arm reference, restored by `theta_ref_deg = null`.
    file_reference: Signal,
    /// The stabiliser choices; the active one's slot is empty (it is in the supervisor).
    choices: Vec<Option<Box<dyn Controller>>>,
    active: usize,
}

impl SteeringHook {
    /// `choices[0]` must be `None` (the scenario's own stabiliser, in the engine); the others
    /// are the alternatives in the order of [`super::Steerable::stabilisers`].
    pub fn new(
        rx: Consumer<Request>,
        file_reference: Signal,
        choices: Vec<Option<Box<dyn Controller>>>,
    ) -> Self {
        Self {
            rx,
            file_reference,
            choices,
            active: 0,
        }
    }

    fn apply(&mut self, e: &mut Engine, k: u64, t: f64, cmd: Command) -> Result<(), &'static str> {
        match cmd {
            Command::ThetaRef(Some(v)) => {
                e.reference = Signal::Constant { value: v };
                Ok(())
            }
            Command::ThetaRef(None) => {
                e.reference = self.file_reference;
                Ok(())
            }
            Command::Start => e.supervisor.release(),
            Command::Stop => {
                e.request_stop();
                Ok(())
            }
            Command::Reswing => e.supervisor.reswing(t, k),
            Command::Replan => e.supervisor.request_replan(),
            Command::Stabiliser { index, .. } => {
                let i = index as usize;
                if i == self.active {
                    return Err("already the stabiliser");
                }
                let c = self
                    .choices
                    .get_mut(i)
                    .and_then(Option::take)
                    .ok_or("no such stabiliser")?;
                let x = e
                    .trace()
                    .last()
                    .map_or(State::zeros(), |r| State::from(r.est));
                let old = e.supervisor.replace_stabiliser(c, &x, t);
                self.choices[self.active] = old;
                self.active = i;
                Ok(())
            }
            Command::MpcWeights { controller, q, r } => e
                .supervisor
                .tune(controller, Tuning::MpcWeights { q, r })
                .map(|_| ()),
            Command::Vsat(v) => {
                let trip = e.safety.config().theta_trip_deg;
                e.safety.set_limits(v, trip)
            }
            Command::ThetaTrip(d) => {
                let vsat = e.safety.config().vsat;
                e.safety.set_limits(vsat, d)
            }
        }
    }
}

impl CommandHook for SteeringHook {
    fn before_tick(&mut self, e: &mut Engine, k: u64, t: f64) {
        for _ in 0..MAX_PER_TICK {
            let Ok(req) = self.rx.pop() else { break };
            let outcome = self.apply(e, k, t, req.cmd);
            e.telemetry.push(Record::Live(LiveEvent {
                t,
                k,
                seq: req.seq,
                command: req.cmd,
                outcome,
            }));
        }
    }
}
