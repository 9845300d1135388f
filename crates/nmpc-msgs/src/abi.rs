//! The message ABI (version [`ABI_VERSION`]).
//!
//! Every message is `#[repr(C)]`, `Copy`, fixed size, free of pointers and of implicit padding
//! (padding is spelled out as `_pad` fields that are always written as 0), and derives
//! iceoryx2's `ZeroCopySend` with an explicit `type_name` carrying the ABI version, e.g.
//! `"nmpc::Measurement::v1"`. iceoryx2 compares the type name, size and alignment when a
//! process opens a service, so a process built against another ABI version is refused
//! (`PublishSubscribeOpenError::IncompatibleTypes`) instead of misreading memory.
//!
//! Changing any layout here means bumping [`ABI_VERSION`] and every `type_name`; the
//! `layout` tests pin sizes and offsets so an accidental change fails the build's tests.
//!
//! Flags are `u32` (0 or 1, or bit masks), never `bool`/Rust enums, so a foreign writer can
//! not produce an invalid value; typed accessors convert them.

use core::fmt;

use iceoryx2::prelude::ZeroCopySend;
/// The statuses' one home is `nmpc_core::status`; the ABI carries them as `u32`.
pub use nmpc_core::status::{CommandStatus, EstimateStatus, HoldReason, PlantState};

/// Version of this ABI; also stored in every [`Header`] and part of every type name.
pub const ABI_VERSION: u32 = 4;

/// Fixed capacity of every joint array (ABI v4): a 7-joint arm with a gripper, or two
/// 6-joint arms, as `nmpc_core::rbd` models (v3 held 6).
pub const MAX_JOINTS: usize = 12;

/// `Header::applied_seq`-style "no sequence" marker (e.g. no command applied yet at `k = 0`).
pub const NO_SEQ: u64 = u64::MAX;

/// Common header of every message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("nmpc::Header::v4")]
pub struct Header {
    /// Sequence number: the tick `k` for loop messages, a counter for [`Control`].
    pub seq: u64,
    /// Sample time `t_k = k * h` in ns since tick 0 (not a clock reading).
    pub sample_time_ns: u64,
    /// `CLOCK_MONOTONIC` ns when the message was published; stamped by
    /// [`Publisher::publish`](crate::Publisher::publish) right before the send.
    pub publish_time_ns: u64,
    /// [`ABI_VERSION`] of the writer.
    pub abi_version: u32,
    /// What kind of tick the message belongs to: a [`TickKind`] as `u32` (0, a tick of the
    /// run, for [`Control`] and every message of an ordinary tick).
    pub kind: u32,
}

/// The kind of tick a loop message belongs to ([`Header::kind`]).
///
/// - `Tick`: tick `k` of the run (`seq = k`).
/// - `WarmUp`: a warm-up round before tick 0 (`seq` counts the rounds from 0): the plant
///   publishes a measurement, the observer and the controller compute their answers on copies
///   of their state and publish them, the plant receives the command; nothing is integrated
///   and no state changes. It warms the chain (pages, caches, connections, timers) so that
///   tick 0 is not the first round trip.
/// - `Skipped`: tick `k` ran without the controller: the plant woke a whole period or more
///   after its deadline (a stall), so the world went on with the held (or safe) torque; its
///   measurement and the observer's estimate are published for the record, no command is
///   awaited, and the controller does not answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum TickKind {
    /// A tick of the run.
    Tick = 0,
    /// A warm-up round before tick 0.
    WarmUp = 1,
    /// A tick the plant ran without the controller (it woke a period or more late).
    Skipped = 2,
}

impl TickKind {
    /// From the `u32` form (`None` for an unknown value).
    pub fn from_u32(v: u32) -> Option<Self> {
        match v {
            0 => Some(Self::Tick),
            1 => Some(Self::WarmUp),
            2 => Some(Self::Skipped),
            _ => None,
        }
    }
}

impl Header {
    /// A header for tick `seq` at sample time `sample_time_ns`; `publish_time_ns` is left 0
    /// for the publisher to stamp.
    pub const fn new(seq: u64, sample_time_ns: u64) -> Self {
        Self::of_kind(seq, sample_time_ns, TickKind::Tick)
    }

    /// A header of `kind` (see [`TickKind`]).
    pub const fn of_kind(seq: u64, sample_time_ns: u64, kind: TickKind) -> Self {
        Self {
            seq,
            sample_time_ns,
            publish_time_ns: 0,
            abi_version: ABI_VERSION,
            kind: kind as u32,
        }
    }

    /// The decoded kind (`None` for an unknown value, which readers treat as not a tick of
    /// the run).
    pub fn tick_kind(&self) -> Option<TickKind> {
        TickKind::from_u32(self.kind)
    }

    /// True for a message of an ordinary or a skipped tick of the run (not a warm-up round,
    /// not an unknown kind).
    pub fn is_run_tick(&self) -> bool {
        matches!(self.tick_kind(), Some(TickKind::Tick | TickKind::Skipped))
    }

    /// True for a message of a skipped tick.
    pub fn is_skipped(&self) -> bool {
        self.tick_kind() == Some(TickKind::Skipped)
    }

    /// True for a warm-up round's message.
    pub fn is_warm_up(&self) -> bool {
        self.tick_kind() == Some(TickKind::WarmUp)
    }
}

/// Error of [`JointVec::from_slice`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("{len} joints exceed the message capacity MAX_JOINTS = {MAX_JOINTS}")]
pub struct TooManyJoints {
    /// The rejected length.
    pub len: usize,
}

/// A joint-space vector of fixed capacity [`MAX_JOINTS`] with a `count`.
///
/// Entries at and beyond `count` are kept 0. Accessors clamp `count` to the capacity, so a
/// corrupt count can never index out of bounds.
#[repr(C)]
#[derive(Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("nmpc::JointVec::v4")]
pub struct JointVec {
    count: u32,
    _pad: u32,
    values: [f64; MAX_JOINTS],
}

impl JointVec {
    /// The count and all [`MAX_JOINTS`] slots as stored, unclamped (for bit-for-bit
    /// comparisons of a whole message).
    pub fn raw(&self) -> (u32, &[f64; MAX_JOINTS]) {
        (self.count, &self.values)
    }

    /// `n` zeros (clamped to [`MAX_JOINTS`]).
    pub const fn zeros(n: usize) -> Self {
        let n = if n > MAX_JOINTS { MAX_JOINTS } else { n };
        Self {
            count: n as u32,
            _pad: 0,
            values: [0.0; MAX_JOINTS],
        }
    }

    /// Copies `values` (at most [`MAX_JOINTS`] entries).
    pub fn from_slice(values: &[f64]) -> Result<Self, TooManyJoints> {
        if values.len() > MAX_JOINTS {
            return Err(TooManyJoints { len: values.len() });
        }
        let mut v = Self::zeros(values.len());
        v.values[..values.len()].copy_from_slice(values);
        Ok(v)
    }

    /// Number of joints.
    pub fn len(&self) -> usize {
        (self.count as usize).min(MAX_JOINTS)
    }

    /// True when it holds no joints.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The first `len()` values.
    pub fn as_slice(&self) -> &[f64] {
        &self.values[..self.len()]
    }

    /// The first `len()` values, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [f64] {
        let n = self.len();
        &mut self.values[..n]
    }

    /// The joints as a fixed array of `N` (`None` if `len() != N`).
    pub fn to_array<const N: usize>(&self) -> Option<[f64; N]> {
        self.as_slice().try_into().ok()
    }
}

impl fmt::Debug for JointVec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_list().entries(self.as_slice()).finish()
    }
}

impl<const N: usize> From<[f64; N]> for JointVec {
    /// # Panics
    /// If `N > MAX_JOINTS` (a compile-time-known programming error).
    fn from(values: [f64; N]) -> Self {
        Self::from_slice(&values).expect("array longer than MAX_JOINTS")
    }
}

impl core::ops::Index<usize> for JointVec {
    type Output = f64;
    fn index(&self, i: usize) -> &f64 {
        &self.as_slice()[i]
    }
}

impl core::ops::IndexMut<usize> for JointVec {
    fn index_mut(&mut self, i: usize) -> &mut f64 {
        &mut self.as_mut_slice()[i]
    }
}

/// Converts a 0/1 flag field to `bool` (any non-zero is true).
#[inline]
pub const fn flag(v: u32) -> bool {
    v != 0
}

/// Converts a `bool` to a 0/1 flag field.
#[inline]
pub const fn to_flag(b: bool) -> u32 {
    b as u32
}

/// `plant -> observer, monitor`: measurement `k`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("nmpc::Measurement::v4")]
pub struct Measurement {
    /// `seq = k`, `sample_time_ns = t_k`.
    pub header: Header,
    /// Measured joint angles `y_k = q(t_k)`.
    pub y: JointVec,
    /// Torque the plant actually applied over `[t_{k-1}, t_k)` (zeros at `k = 0`).
    /// The plant is the one authority on what was applied.
    pub applied_u: JointVec,
    /// The `eta^` that came with the applied torque (zeros at `k = 0`).
    pub applied_eta: JointVec,
    /// `seq` of the command whose torque was applied over `[t_{k-1}, t_k)`: `k - 1` normally,
    /// older when held, [`NO_SEQ`] when none was applied yet.
    pub applied_seq: u64,
    /// 1 when that torque was a hold because command `k - 1` missed its deadline.
    pub torque_held: u32,
    /// The plant's [`PlantState`] over `[t_{k-1}, t_k)` as `u32`.
    pub plant_state: u32,
}

impl Measurement {
    /// True when the applied torque was a hold after a deadline miss.
    pub fn is_hold(&self) -> bool {
        flag(self.torque_held)
    }
}

/// `observer -> controller, monitor`: estimate `k`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("nmpc::Estimate::v4")]
pub struct Estimate {
    /// `seq = k`, `sample_time_ns = t_k`.
    pub header: Header,
    /// Estimated joint angles `q^_k`.
    pub qhat: JointVec,
    /// Observer velocity state `v^_k`.
    pub vhat: JointVec,
    /// `CLOCK_MONOTONIC` ns when measurement `k` was received by the observer.
    pub measurement_received_ns: u64,
    /// `CLOCK_MONOTONIC` ns when measurement `k` was published by the plant (its header's
    /// publish time; 0 when unknown): the age of the estimate's input.
    pub measurement_published_ns: u64,
    /// Observer compute time for tick `k` in ns.
    pub compute_ns: u64,
    /// How this estimate was made: an [`EstimateStatus`] as `u32`.
    pub status: u32,
    /// Measurements missing (never received) just before this one, predicted over.
    pub missed: u32,
    /// `seq` of the command whose torque the plant applied over `[t_{k-1}, t_k)`, from
    /// measurement `k` ([`Measurement::applied_seq`]): the controller learns from it whether
    /// its command `k - 1` was applied (when not, it does not integrate against it).
    pub applied_seq: u64,
}

impl Estimate {
    /// The decoded status.
    pub fn status(&self) -> EstimateStatus {
        EstimateStatus::from_u32(self.status)
    }
}

/// `controller -> plant, monitor`: command `k`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("nmpc::Command::v4")]
pub struct Command {
    /// `seq = k`, `sample_time_ns = t_k`.
    pub header: Header,
    /// Torque `u_k` (after clipping: the torque to apply).
    pub u: JointVec,
    /// Disturbance estimate `eta^_k`.
    pub eta: JointVec,
    /// Bit `i` set when joint `i`'s torque was clipped by the limit.
    pub clipped_mask: u32,
    /// A [`CommandStatus`] as `u32`: whether this command is to be applied at all.
    pub status: u32,
    /// `CLOCK_MONOTONIC` ns when estimate `k` was received by the controller.
    pub estimate_received_ns: u64,
    /// Controller compute time for tick `k` in ns.
    pub compute_ns: u64,
}

impl Command {
    /// The decoded status.
    pub fn status(&self) -> CommandStatus {
        CommandStatus::from_u32(self.status)
    }

    /// True when joint `i`'s torque was clipped.
    pub fn is_clipped(&self, i: usize) -> bool {
        i < 32 && self.clipped_mask & (1 << i) != 0
    }

    /// Marks joint `i` as clipped (or not).
    pub fn set_clipped(&mut self, i: usize, clipped: bool) {
        if i < 32 {
            if clipped {
                self.clipped_mask |= 1 << i;
            } else {
                self.clipped_mask &= !(1 << i);
            }
        }
    }

    /// True when any joint was clipped.
    pub fn any_clipped(&self) -> bool {
        self.clipped_mask != 0
    }
}

/// `plant -> monitor`: ground truth and the plant's timing of tick `k`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("nmpc::Truth::v4")]
pub struct Truth {
    /// `seq = k`, `sample_time_ns = t_k`.
    pub header: Header,
    /// True joint angles `q(t_k)`.
    pub q: JointVec,
    /// True joint velocities `q'(t_k)`.
    pub qdot: JointVec,
    /// Torque the plant applies over `[t_k, t_{k+1})`: `u_k`, or the held torque on a miss.
    pub applied_u: JointVec,
    /// Disturbance `b(t_k)` held over the same interval.
    pub disturbance: JointVec,
    /// The `eta^` that came with the applied torque (recorded as `eta^_k` of the row).
    pub applied_eta: JointVec,
    /// `seq` of the command whose torque is applied ([`NO_SEQ`] if none yet).
    pub applied_seq: u64,
    /// `CLOCK_MONOTONIC` ns when the plant woke for tick `k`.
    pub wake_ns: u64,
    /// `wake_ns - (t0 + k*h)`: wake-up lateness in ns (0 in lockstep).
    pub wake_lateness_ns: u64,
    /// `CLOCK_MONOTONIC` ns when measurement `k` was published.
    pub measurement_published_ns: u64,
    /// `CLOCK_MONOTONIC` ns when command `k` was received; 0 if it missed the deadline.
    pub command_received_ns: u64,
    /// Plant integration compute time (RK4 substeps) in ns.
    pub integration_ns: u64,
    /// 1 when command `k` missed its deadline (the torque was held).
    pub deadline_miss: u32,
    /// Why the torque was held: a [`HoldReason`] as `u32` (0 when command `k` was applied).
    pub hold_reason: u32,
    /// The plant's [`PlantState`] over `[t_k, t_{k+1})` as `u32`.
    pub plant_state: u32,
    /// Consecutive ticks up to `k` without a valid command (0 when command `k` was applied).
    pub invalid_streak: u32,
}

impl Truth {
    /// True when command `k` missed its deadline.
    pub fn is_miss(&self) -> bool {
        flag(self.deadline_miss)
    }
}

/// What a [`Control`] message asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControlCommand {
    /// Start the run: tick 0 is due at `t0_ns`.
    Start = 1,
    /// Stop after the current tick and shut down cleanly.
    Stop = 2,
    /// Stop at once (error elsewhere).
    Abort = 3,
}

impl TryFrom<u32> for ControlCommand {
    type Error = u32;
    fn try_from(v: u32) -> Result<Self, u32> {
        match v {
            1 => Ok(Self::Start),
            2 => Ok(Self::Stop),
            3 => Ok(Self::Abort),
            other => Err(other),
        }
    }
}

/// Timing mode of a run (docs/design.md section 6): the one mode enum of the project, on the
/// command line (`--mode`), in the plant's `Start` and in the reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum TimingMode {
    /// The plant wakes at `t0 + k*h`; a late command is a deadline miss.
    Realtime = 1,
    /// The plant waits for command `k` without a clock (watchdog only).
    Lockstep = 2,
}

impl From<TimingMode> for nmpc_core::report::RunMode {
    fn from(m: TimingMode) -> Self {
        match m {
            TimingMode::Realtime => Self::Realtime,
            TimingMode::Lockstep => Self::Lockstep,
        }
    }
}

impl TimingMode {
    /// Both modes.
    pub const ALL: [TimingMode; 2] = [TimingMode::Realtime, TimingMode::Lockstep];

    /// The name used on the command line and in reports.
    pub const fn name(self) -> &'static str {
        match self {
            TimingMode::Realtime => "realtime",
            TimingMode::Lockstep => "lockstep",
        }
    }

    /// The mode of a name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }
}

impl fmt::Display for TimingMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl TryFrom<u32> for TimingMode {
    type Error = u32;
    fn try_from(v: u32) -> Result<Self, u32> {
        match v {
            1 => Ok(Self::Realtime),
            2 => Ok(Self::Lockstep),
            other => Err(other),
        }
    }
}

/// `launcher -> everyone`: run control.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("nmpc::Control::v4")]
pub struct Control {
    /// `seq` counts control messages of the run; `sample_time_ns` is 0.
    pub header: Header,
    /// A [`ControlCommand`] as `u32`.
    pub command: u32,
    /// A [`TimingMode`] as `u32`.
    pub mode: u32,
    /// `CLOCK_MONOTONIC` ns at which tick 0 is due (Start).
    pub t0_ns: u64,
    /// Period `h` in ns (100_000 for 10 kHz).
    pub period_ns: u64,
    /// Number of ticks `N` of the run.
    pub n_ticks: u64,
    /// Watchdog in ns: how long a lockstep peer may be silent before the run fails.
    pub watchdog_ns: u64,
    /// Warm-up rounds before tick 0 (Start): round `w` is due at
    /// `t0_ns - (warmup_ticks - w) * period_ns` in realtime.
    pub warmup_ticks: u64,
}

impl Control {
    /// A `Start` message.
    pub fn start(seq: u64, mode: TimingMode, t0_ns: u64, period_ns: u64, n_ticks: u64) -> Self {
        Self {
            header: Header::new(seq, 0),
            command: ControlCommand::Start as u32,
            mode: mode as u32,
            t0_ns,
            period_ns,
            n_ticks,
            watchdog_ns: 0,
            warmup_ticks: 0,
        }
    }

    /// A `Stop` (or `Abort`) message.
    pub fn stop(seq: u64, command: ControlCommand) -> Self {
        Self {
            header: Header::new(seq, 0),
            command: command as u32,
            ..Self::default()
        }
    }

    /// The decoded command (`Err(raw)` for an unknown value).
    pub fn command(&self) -> Result<ControlCommand, u32> {
        ControlCommand::try_from(self.command)
    }

    /// The decoded timing mode (`Err(raw)` for an unknown value).
    pub fn mode(&self) -> Result<TimingMode, u32> {
        TimingMode::try_from(self.mode)
    }
}

#[cfg(test)]
mod layout {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    fn type_name_of<T: ZeroCopySend>() -> &'static str {
        // SAFETY: reading the type name has no preconditions beyond the trait's layout contract.
        unsafe { <T as ZeroCopySend>::type_name() }
    }

    /// A [`JointVec`]'s size in ABI v4: a count, its pad and 12 values.
    const JV: usize = 8 + 8 * 12;

    #[test]
    fn sizes_and_alignment_are_pinned() {
        assert_eq!(MAX_JOINTS, 12, "ABI v4's capacity");
        assert_eq!(size_of::<Header>(), 32);
        assert_eq!(size_of::<JointVec>(), JV);
        assert_eq!(size_of::<Measurement>(), 32 + 3 * JV + 8 + 8);
        assert_eq!(size_of::<Estimate>(), 32 + 2 * JV + 24 + 8 + 8);
        assert_eq!(size_of::<Command>(), 32 + 2 * JV + 8 + 16);
        assert_eq!(size_of::<Truth>(), 32 + 5 * JV + 6 * 8 + 16);
        assert_eq!(size_of::<Control>(), 32 + 8 + 5 * 8);
        // As docs/record-format.md's table of entry lengths gives them.
        assert_eq!(
            [
                size_of::<Measurement>(),
                size_of::<Estimate>(),
                size_of::<Command>(),
                size_of::<Truth>(),
            ],
            [360, 280, 264, 616]
        );
        for a in [
            align_of::<Header>(),
            align_of::<JointVec>(),
            align_of::<Measurement>(),
            align_of::<Estimate>(),
            align_of::<Command>(),
            align_of::<Truth>(),
            align_of::<Control>(),
        ] {
            assert_eq!(a, 8);
        }
    }

    #[test]
    fn offsets_have_no_implicit_padding() {
        assert_eq!(offset_of!(Header, publish_time_ns), 16);
        assert_eq!(offset_of!(Header, abi_version), 24);
        assert_eq!(offset_of!(Header, kind), 28);
        assert_eq!(offset_of!(Estimate, applied_seq), 32 + 2 * JV + 32);
        assert_eq!(offset_of!(Control, warmup_ticks), 72);
        assert_eq!(offset_of!(Measurement, y), 32);
        assert_eq!(offset_of!(Measurement, applied_seq), 32 + 3 * JV);
        assert_eq!(offset_of!(Estimate, measurement_received_ns), 32 + 2 * JV);
        assert_eq!(offset_of!(Command, clipped_mask), 32 + 2 * JV);
        assert_eq!(offset_of!(Command, estimate_received_ns), 32 + 2 * JV + 8);
        assert_eq!(offset_of!(Truth, applied_seq), 32 + 5 * JV);
        assert_eq!(offset_of!(Truth, deadline_miss), 32 + 5 * JV + 6 * 8);
        assert_eq!(offset_of!(Control, t0_ns), 40);
    }

    #[test]
    fn type_names_carry_the_abi_version() {
        let names = [
            type_name_of::<Header>(),
            type_name_of::<JointVec>(),
            type_name_of::<Measurement>(),
            type_name_of::<Estimate>(),
            type_name_of::<Command>(),
            type_name_of::<Truth>(),
            type_name_of::<Control>(),
        ];
        assert_eq!(names[2], "nmpc::Measurement::v4");
        for n in names {
            assert!(n.starts_with("nmpc::"), "{n}");
            assert!(n.ends_with(&format!("::v{ABI_VERSION}")), "{n}");
        }
    }

    #[test]
    fn joint_vec_behaviour() {
        let v = JointVec::from_slice(&[1.0, 2.0]).unwrap();
        assert_eq!(v.len(), 2);
        assert_eq!(v.as_slice(), &[1.0, 2.0]);
        assert_eq!(v.to_array::<2>(), Some([1.0, 2.0]));
        assert_eq!(v.to_array::<3>(), None);
        assert_eq!(v[1], 2.0);
        assert_eq!(format!("{v:?}"), "[1.0, 2.0]");
        let seven = JointVec::from_slice(&[0.5; 7]).unwrap();
        assert_eq!(seven.len(), 7);
        assert_eq!(seven.raw().1[7..], [0.0; MAX_JOINTS - 7]);
        assert_eq!(JointVec::from_slice(&[0.0; MAX_JOINTS]).unwrap().len(), 12);
        assert_eq!(
            JointVec::from_slice(&[0.0; 13]),
            Err(TooManyJoints { len: 13 })
        );
        assert_eq!(JointVec::zeros(99).len(), MAX_JOINTS);
        let mut w = JointVec::from([3.0, 4.0, 5.0]);
        w[0] = -1.0;
        assert_eq!(w.as_slice(), &[-1.0, 4.0, 5.0]);
        // A corrupt count from a foreign writer is clamped.
        let mut bad = JointVec::zeros(1);
        bad.count = 1000;
        assert_eq!(bad.len(), MAX_JOINTS);
    }

    #[test]
    fn flags_and_control() {
        let mut c = Command::default();
        assert!(!c.any_clipped());
        c.set_clipped(1, true);
        assert!(c.is_clipped(1) && !c.is_clipped(0) && c.any_clipped());
        c.set_clipped(1, false);
        assert!(!c.any_clipped());
        let s = Control::start(0, TimingMode::Realtime, 123, 100_000, 50_000);
        assert_eq!(s.command(), Ok(ControlCommand::Start));
        assert_eq!(s.mode(), Ok(TimingMode::Realtime));
        assert_eq!(s.header.abi_version, ABI_VERSION);
        let mut bad = s;
        bad.command = 77;
        assert_eq!(bad.command(), Err(77));
        assert_eq!(
            Control::stop(1, ControlCommand::Stop).command(),
            Ok(ControlCommand::Stop)
        );
    }
}
