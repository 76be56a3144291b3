//! Sampled control and sensors (docs/sampled.md): what a digital controller on a real
//! capsule sees and does. Position readings with seeded Gaussian noise and quantization,
//! velocity as the backward difference of two readings, the command held between samples
//! (zero-order hold) and applied after a delay.
//!
//! The noise is a pure function of the seed and the order of the readings (SplitMix64 and
//! Box-Muller, no global generator), so a run is as reproducible as one without noise.

use std::collections::VecDeque;

use crate::math;
use crate::spec::SensorSpec;

/// SplitMix64 (Steele, Lea and Flood 2014): a small, full-period generator whose output
/// passes BigCrush; one per sensor stream.
#[derive(Debug, Clone)]
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1]: 53 random bits, never 0 (the logarithm below needs that).
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal by Box-Muller (one of the pair; the other is dropped so that every
    /// reading consumes the same two draws).
    fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * math::ln(u1)).sqrt() * math::cos(std::f64::consts::TAU * u2)
    }
}

/// One position sensor with its own noise stream.
#[derive(Debug, Clone)]
pub(crate) struct Sensor {
    /// [m]
    noise_sd: f64,
    /// [m]; 0: none.
    quantization: f64,
    rng: Rng,
}

impl Sensor {
    /// `stream` separates the sensors of one seed (adding one does not change another's
    /// noise).
    pub(crate) fn new(spec: &SensorSpec, seed: u64, stream: u64) -> Sensor {
        Sensor {
            noise_sd: spec.noise_sd,
            quantization: spec.quantization,
            rng: Rng(seed ^ stream.wrapping_mul(0xd1b5_4a32_d192_ed03)),
        }
    }

    /// A reading [m] of the true position `x` [m].
    pub(crate) fn read(&mut self, x: f64) -> f64 {
        let noisy = if self.noise_sd > 0.0 {
            x + self.noise_sd * self.rng.normal()
        } else {
            x
        };
        if self.quantization > 0.0 {
            self.quantization * (noisy / self.quantization).round()
        } else {
            noisy
        }
    }
}

/// Sensor streams.
pub(crate) const INNER_STREAM: u64 = 1;
pub(crate) const CAPSULE_STREAM: u64 = 2;

/// The sampled controller's clock and memory: the next sample, the commands computed but
/// not yet applied, the force held now, and the last reading (for the velocity).
#[derive(Debug, Clone)]
pub(crate) struct Sampler {
    /// [s]
    period: f64,
    /// [s]
    delay: f64,
    /// Index of the next sample, at `next * period`.
    next: u64,
    /// (apply at [s], command [N]), in time order.
    pending: VecDeque<(f64, f64)>,
    /// The force held now [N] (0 before the first command arrives).
    pub(crate) held: f64,
    /// The IM position sensor (exact readings without one).
    inner: Option<Sensor>,
    /// The previous IM reading [m] (none before the first sample).
    last: Option<f64>,
    /// The last reading [m], for the series.
    pub(crate) reading: f64,
}

/// What a sampling instant asks of the runner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Due {
    /// Read the IM at this sample; the runner computes the command from the returned
    /// (position [m], velocity [m/s]) and hands it to [`Sampler::command`].
    Measure,
    /// A command arrived: the held force changed.
    Apply,
}

impl Sampler {
    pub(crate) fn new(period: f64, delay: f64, inner: Option<Sensor>, x0: f64) -> Sampler {
        Sampler {
            period,
            delay,
            next: 0,
            pending: VecDeque::new(),
            held: 0.0,
            inner,
            last: None,
            reading: x0,
        }
    }

    /// The next instant [s] at which something is due: a sample or a command's arrival.
    pub(crate) fn next_instant(&self) -> f64 {
        let sample = self.next as f64 * self.period;
        match self.pending.front() {
            Some(&(at, _)) => at.min(sample),
            None => sample,
        }
    }

    /// What is due at `t` [s], the arrivals first (a command computed at t_k - delay acts
    /// before the sample at t_k is read); `None` when nothing is.
    pub(crate) fn due(&mut self, t: f64) -> Option<Due> {
        if let Some(&(at, f)) = self.pending.front()
            && at <= t
        {
            self.pending.pop_front();
            self.held = f;
            return Some(Due::Apply);
        }
        (self.next as f64 * self.period <= t).then_some(Due::Measure)
    }

    /// Reads the IM at the due sample: (position [m], velocity [m/s]) as the controller
    /// sees them. The velocity is the backward difference of the last two readings, 0 at
    /// the first sample (the run starts at rest).
    pub(crate) fn measure(&mut self, x: f64) -> (f64, f64) {
        let r = match &mut self.inner {
            Some(s) => s.read(x),
            None => x,
        };
        let v = self.last.map_or(0.0, |p| (r - p) / self.period);
        self.last = Some(r);
        self.reading = r;
        (r, v)
    }

    /// Queues the command [N] computed at the due sample; it acts after the delay (at once
    /// without one, which [`Sampler::due`] then reports as an arrival).
    pub(crate) fn command(&mut self, f: f64) {
        let t = self.next as f64 * self.period;
        self.next += 1;
        self.pending.push_back((t + self.delay, f));
    }
}
