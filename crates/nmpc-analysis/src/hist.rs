//! The histograms of a run's loop latencies ([`Hist`]), and the tap that receives each value
//! recorded into them with its tick ([`TickValues`]): the monitor's timing records, a fault
//! report's per-tick records and a soak's intervals listen.

/// The histograms of a run's loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Hist {
    /// Measurement k published -> command k received at the plant.
    Loop,
    /// Measurement k published -> received by the observer.
    HopMeasurementObserver,
    /// Estimate k published -> received by the controller.
    HopEstimateController,
    /// Command k published -> received by the plant.
    HopCommandPlant,
    /// The observer's compute time per tick.
    ObserverCompute,
    /// The controller's compute time per tick.
    ControllerCompute,
    /// The plant's integration time per tick.
    PlantIntegration,
    /// How late the plant woke after its deadline t0 + k h.
    WakeLateness,
}

impl Hist {
    /// Every histogram, in report order.
    pub const ALL: [Hist; 8] = [
        Hist::Loop,
        Hist::HopMeasurementObserver,
        Hist::HopEstimateController,
        Hist::HopCommandPlant,
        Hist::ObserverCompute,
        Hist::ControllerCompute,
        Hist::PlantIntegration,
        Hist::WakeLateness,
    ];

    /// The loop latency and the hops: the series of `latency.png`.
    pub const LATENCIES: [Hist; 4] = [
        Hist::Loop,
        Hist::HopMeasurementObserver,
        Hist::HopEstimateController,
        Hist::HopCommandPlant,
    ];

    /// Its index in [`Hist::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// Its key in `report.json`'s `timing` (values in us).
    pub fn key(self) -> &'static str {
        match self {
            Hist::Loop => "loop_latency_us",
            Hist::HopMeasurementObserver => "hop_measurement_observer_us",
            Hist::HopEstimateController => "hop_estimate_controller_us",
            Hist::HopCommandPlant => "hop_command_plant_us",
            Hist::ObserverCompute => "observer_compute_us",
            Hist::ControllerCompute => "controller_compute_us",
            Hist::PlantIntegration => "plant_integration_us",
            Hist::WakeLateness => "wake_lateness_us",
        }
    }

    /// Its file name stem (`<stem>.hgrm`).
    pub fn stem(self) -> &'static str {
        self.key().trim_end_matches("_us")
    }

    /// A short human-readable name (tables, plot legends).
    pub fn label(self) -> &'static str {
        match self {
            Hist::Loop => "loop",
            Hist::HopMeasurementObserver => "measurement -> observer",
            Hist::HopEstimateController => "estimate -> controller",
            Hist::HopCommandPlant => "command -> plant",
            Hist::ObserverCompute => "observer compute",
            Hist::ControllerCompute => "controller compute",
            Hist::PlantIntegration => "plant integration",
            Hist::WakeLateness => "plant wake lateness",
        }
    }
}

/// Receives every value the monitor's timing records, with the tick it belongs to (the soak's
/// per-interval histograms). `()` ignores them.
pub trait TickValues {
    /// `ns` was recorded into histogram `h` for tick `k`.
    fn value(&mut self, h: Hist, k: u64, ns: u64);
}

impl TickValues for () {
    #[inline(always)]
    fn value(&mut self, _h: Hist, _k: u64, _ns: u64) {}
}

impl<T: TickValues + ?Sized> TickValues for &mut T {
    #[inline]
    fn value(&mut self, h: Hist, k: u64, ns: u64) {
        (**self).value(h, k, ns);
    }
}

impl<A: TickValues, B: TickValues> TickValues for (A, B) {
    #[inline]
    fn value(&mut self, h: Hist, k: u64, ns: u64) {
        self.0.value(h, k, ns);
        self.1.value(h, k, ns);
    }
}

impl<T: TickValues> TickValues for Option<T> {
    #[inline]
    fn value(&mut self, h: Hist, k: u64, ns: u64) {
        if let Some(t) = self {
            t.value(h, k, ns);
        }
    }
}
