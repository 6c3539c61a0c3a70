//! Small `Copy` types shared by the loop, the supervisor, the safety layer and the telemetry:
//! they travel through the lock-free queue, so none of them owns heap memory.

use serde::Serialize;

/// `Display` of the named enums: their name in logs and the summary (`as_str`).
macro_rules! display_as_str {
    ($($t:ty),*) => {$(
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }
    )*};
}

display_as_str!(Mode, Fault, Phase);

/// Supervisor mode. The state machine is
/// `Idle -> SwingUp -> Catch -> Balance -> (Fall -> SwingUp)`, plus `Track` (arm position
/// control with the pendulum hanging) and the latched `Fault`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Motor at 0 V, waiting (start-up hold, or no controller can act).
    #[default]
    Idle,
    /// The swing-up controller (energy law, open-loop replay or MPC) is active.
    SwingUp,
    /// Just handed over to the stabiliser; becomes `Balance` once it has settled.
    Catch,
    /// Balancing upright with the balance controller (the stabiliser unless an MPC is set).
    Balance,
    /// Arm position control with the pendulum hanging (section 6).
    Track,
    /// The pendulum left the balance window; motor off until the swing-up takes over.
    Fall,
    /// A safety fault is latched: motor off until an explicit reset.
    Fault,
}

impl Mode {
    /// Lower-case name, as in the logs and the summary.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Idle => "idle",
            Mode::SwingUp => "swing_up",
            Mode::Catch => "catch",
            Mode::Balance => "balance",
            Mode::Track => "track",
            Mode::Fall => "fall",
            Mode::Fault => "fault",
        }
    }

    /// A small integer for plots (the order of the state machine).
    pub fn index(self) -> u8 {
        match self {
            Mode::Idle => 0,
            Mode::SwingUp => 1,
            Mode::Catch => 2,
            Mode::Balance => 3,
            Mode::Track => 4,
            Mode::Fall => 5,
            Mode::Fault => 6,
        }
    }

    /// Every mode, in the state machine's order (that of [`Mode::index`]).
    pub const ALL: [Mode; 7] = [
        Mode::Idle,
        Mode::SwingUp,
        Mode::Catch,
        Mode::Balance,
        Mode::Track,
        Mode::Fall,
        Mode::Fault,
    ];

    /// The inverse of [`Mode::as_str`].
    pub fn from_name(s: &str) -> Option<Mode> {
        Mode::ALL.into_iter().find(|m| m.as_str() == s)
    }

    /// True in the modes where the pendulum is held upright.
    pub fn is_upright(self) -> bool {
        matches!(self, Mode::Catch | Mode::Balance)
    }
}

/// A latched safety fault. Only an explicit reset clears it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Fault {
    /// |theta| exceeded the trip angle (arm travel limit).
    ThetaLimit,
    /// The controller asked for a NaN or infinite voltage.
    NonFiniteCommand,
    /// The measurement (for longer than the ride-through window) or the estimate is NaN or
    /// infinite.
    NonFiniteMeasurement,
    /// The device returned no fresh sample for longer than the ride-through window.
    StaleMeasurement,
    /// The angles jumped further than any input can move them, for longer than the
    /// ride-through window (a miscounting encoder or transport).
    ImplausibleMeasurement,
    /// An encoder count stayed frozen while the model predicted motion, for longer than the
    /// ride-through window.
    EncoderFrozen,
    /// No successful write for the watchdog period.
    Watchdog,
    /// The amplifier reports a fault (over-temperature).
    AmplifierFault,
    /// The QUBE reports a prolonged stall (it disables the amplifier itself).
    StallError,
    /// The arm encoder and the tachometer disagree (a frozen or miscounting encoder, which
    /// would otherwise defeat the theta trip).
    EncoderTachMismatch,
    /// The stabiliser (the last line of control) failed.
    StabiliserFailed,
    /// The run was stopped by a signal (SIGINT/SIGTERM) or the caller.
    Stopped,
}

impl Fault {
    /// The fault's name in logs and the summary.
    pub fn as_str(self) -> &'static str {
        match self {
            Fault::ThetaLimit => "theta_limit",
            Fault::NonFiniteCommand => "non_finite_command",
            Fault::NonFiniteMeasurement => "non_finite_measurement",
            Fault::StaleMeasurement => "stale_measurement",
            Fault::ImplausibleMeasurement => "implausible_measurement",
            Fault::EncoderFrozen => "encoder_frozen",
            Fault::Watchdog => "watchdog",
            Fault::AmplifierFault => "amplifier_fault",
            Fault::StallError => "stall_error",
            Fault::EncoderTachMismatch => "encoder_tach_mismatch",
            Fault::StabiliserFailed => "stabiliser_failed",
            Fault::Stopped => "stopped",
        }
    }
}

/// Why the supervisor changed mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    /// The start-up hold ended.
    Start,
    /// The pendulum entered the catch window.
    CatchWindow,
    /// The stabiliser held the pendulum in the window for the settle time.
    Settled,
    /// The pendulum left the fall window.
    Fell,
    /// The fall hold ended; swinging up again.
    Retry,
    /// The active controller reported a failure (the text says which).
    ControllerFailed(&'static str),
    /// The active controller exceeded its time budget.
    OverBudget,
    /// The active controller finished its job (e.g. the end of a replayed sequence).
    Finished,
    /// A safety fault was latched.
    Fault(Fault),
    /// An explicit reset cleared a fault.
    Reset,
    /// The operator asked for it (a live command; the text says which).
    Operator(&'static str),
    /// The active (optimisation-based) controller's phase made the tick miss its deadline:
    /// the supervisor falls back as for [`Reason::OverBudget`] (see `crate::rt::miss`).
    DeadlineMiss(Phase),
    /// The stabiliser, still in the fall window, predicts on its model that holding the
    /// pendulum takes the arm past `catch_theta_max_deg`: a fall for a stack that re-plans
    /// (its plans keep the arm in bounds), declared before the arm runs out of travel.
    ArmTravel,
}

impl Reason {
    /// A fall: the pendulum left the fall window, or the stabiliser gave it up
    /// ([`Reason::ArmTravel`]).
    pub fn is_fall(self) -> bool {
        matches!(self, Reason::Fell | Reason::ArmTravel)
    }
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reason::Start => f.write_str("start"),
            Reason::CatchWindow => f.write_str("entered catch window"),
            Reason::Settled => f.write_str("settled"),
            Reason::Fell => f.write_str("left fall window"),
            Reason::Retry => f.write_str("retry swing-up"),
            Reason::ControllerFailed(s) => write!(f, "controller failed: {s}"),
            Reason::OverBudget => f.write_str("controller over budget"),
            Reason::Finished => f.write_str("controller finished"),
            Reason::Fault(x) => write!(f, "fault: {x}"),
            Reason::Reset => f.write_str("reset"),
            Reason::Operator(s) => write!(f, "operator: {s}"),
            Reason::DeadlineMiss(p) => write!(f, "deadline miss in {p}"),
            Reason::ArmTravel => f.write_str("stabiliser would run out of arm travel"),
        }
    }
}

/// A timed phase of the loop's tick, in the order the tick runs them: what a deadline miss
/// is attributed to (`crate::rt::miss`) and what the per-tick timing measures. The tick's
/// phases are named in `crate::rt`; `guard` and `record` are bookkeeping and not timed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// The wake-up itself: the time from the deadline to the moment the loop runs.
    Wake,
    /// The device read.
    Read,
    /// The measurement validation and the estimator(s) (the tick's `validate` and
    /// `estimate` phases).
    Estimate,
    /// The supervisor and the active controller (the MPC's feedback solve).
    Decide,
    /// The device write.
    Write,
    /// The post-write phase: the controllers' preparation of the next sample.
    Prepare,
}

impl Phase {
    /// Every phase, in tick order (the index of [`Phase::index`]).
    pub const ALL: [Phase; 6] = [
        Phase::Wake,
        Phase::Read,
        Phase::Estimate,
        Phase::Decide,
        Phase::Write,
        Phase::Prepare,
    ];

    /// The phase's name in logs and the summary.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Wake => "wake",
            Phase::Read => "read",
            Phase::Estimate => "estimate",
            Phase::Decide => "decide",
            Phase::Write => "write",
            Phase::Prepare => "prepare",
        }
    }

    /// Position in [`Phase::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }
}

/// One recorded mode change.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Transition {
    /// Time of the change \[s\] since the start of the run.
    pub t: f64,
    /// Tick index.
    pub k: u64,
    /// Mode before.
    pub from: Mode,
    /// Mode after.
    pub to: Mode,
    /// Why.
    pub reason: Reason,
}

/// Distance of the pendulum angle from upright, wrapped to `[-pi, pi)` (0 = upright).
#[inline]
pub fn alpha_up(alpha: f64) -> f64 {
    qube_plant::angle::wrap_pi_closed_below(alpha - std::f64::consts::PI)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn wrap_and_alpha_up() {
        assert!((alpha_up(PI + 0.1) - 0.1).abs() < 1e-12);
        assert!((alpha_up(-PI - 0.1) + 0.1).abs() < 1e-12);
        assert!((alpha_up(3.0 * PI - 0.05) + 0.05).abs() < 1e-12);
        // Hanging exactly down reads -pi (the `[-pi, pi)` convention logs and controllers keep).
        assert_eq!(alpha_up(0.0), -PI);
    }

    #[test]
    fn phase_index_is_the_order_of_all() {
        for (i, p) in Phase::ALL.into_iter().enumerate() {
            assert_eq!(p.index(), i);
        }
        assert_eq!(
            Reason::DeadlineMiss(Phase::Prepare).to_string(),
            "deadline miss in prepare"
        );
    }

    #[test]
    fn mode_names_round_trip() {
        for (i, m) in Mode::ALL.into_iter().enumerate() {
            assert_eq!(Mode::from_name(m.as_str()), Some(m));
            assert_eq!(m.index() as usize, i);
        }
    }
}
