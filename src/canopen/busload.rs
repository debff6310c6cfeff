//! The bus budget of a cyclic CSP configuration: bits per cycle and the resulting load, with a
//! check that refuses a configuration above a ceiling (the physical limit of one classic bus).
//!
//! A classic data frame with an 11-bit id and n data bytes is 47 + 8n bits (SOF, id, control,
//! data, CRC, delimiters, ACK, EOF and the 3-bit intermission) plus up to
//! `floor((34 + 8n - 1) / 4)` stuff bits (only SOF to CRC, 34 + 8n bits, is stuffed). One cycle is
//! one SYNC plus one RPDO and one TPDO per drive. The ceiling is checked against the worst case
//! (every stuff bit present), which is what the bus must absorb.

/// Data-frame bits without stuffing, for `data_bytes` (0..=8) bytes.
pub const fn frame_bits_nominal(data_bytes: u32) -> u32 {
    47 + 8 * data_bytes
}

/// The most stuff bits a frame with `data_bytes` bytes can need.
pub const fn max_stuff_bits(data_bytes: u32) -> u32 {
    (34 + 8 * data_bytes - 1) / 4
}

/// Worst-case data-frame bits (all stuff bits present).
pub const fn frame_bits_worst(data_bytes: u32) -> u32 {
    frame_bits_nominal(data_bytes) + max_stuff_bits(data_bytes)
}

/// Why a bus configuration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum BusLoadError {
    #[error("bus load: {field} = {value} is invalid: {rule}")]
    Invalid {
        field: &'static str,
        value: f64,
        rule: &'static str,
    },
    #[error(
        "bus load {load_percent:.1} % (worst case: {bits_per_cycle} bits per cycle x {cycle_hz} Hz \
         on {bitrate} bit/s, {drives} drives) exceeds the ceiling of {ceiling_percent:.1} %; \
         lower the cycle rate, shorten the PDOs or split the drives over more buses"
    )]
    OverCeiling {
        load_percent: f64,
        ceiling_percent: f64,
        bits_per_cycle: u32,
        cycle_hz: f64,
        bitrate: u32,
        drives: u32,
    },
}

/// A cyclic bus configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BusConfig {
    /// Bit rate in bit/s (1 000 000 on the bench).
    pub bitrate: u32,
    /// Number of drives, each with one RPDO and one TPDO per cycle.
    pub drives: u32,
    /// RPDO data bytes (6 for the CSP mapping).
    pub rpdo_bytes: u32,
    /// TPDO data bytes (6 for the CSP mapping).
    pub tpdo_bytes: u32,
    /// Cycle (SYNC) rate in Hz.
    pub cycle_hz: f64,
    /// Whether SYNC carries the 1-byte counter.
    pub sync_counter: bool,
    /// Heartbeat period of each drive in seconds (1-byte frames), or 0 for none.
    pub heartbeat_period_s: f64,
}

impl BusConfig {
    /// The controller's standard configuration: CSP PDOs of 6 bytes, SYNC without counter,
    /// no heartbeat load counted.
    pub fn csp(bitrate: u32, drives: u32, cycle_hz: f64) -> BusConfig {
        BusConfig {
            bitrate,
            drives,
            rpdo_bytes: 6,
            tpdo_bytes: 6,
            cycle_hz,
            sync_counter: false,
            heartbeat_period_s: 0.0,
        }
    }
}

/// The computed budget.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BusLoad {
    /// Bits per cycle without stuff bits.
    pub bits_per_cycle_nominal: u32,
    /// Bits per cycle with every stuff bit.
    pub bits_per_cycle_worst: u32,
    /// Load (0..1+) without stuff bits, heartbeats included.
    pub load_nominal: f64,
    /// Load with every stuff bit, heartbeats included: what the ceiling is checked against.
    pub load_worst: f64,
}

impl BusLoad {
    /// Time on the wire of one worst-case cycle, in seconds.
    pub fn cycle_wire_time_worst_s(&self, bitrate: u32) -> f64 {
        self.bits_per_cycle_worst as f64 / bitrate as f64
    }
}

impl BusConfig {
    fn validate(&self) -> Result<(), BusLoadError> {
        let invalid = |field, value, rule| Err(BusLoadError::Invalid { field, value, rule });
        if self.bitrate == 0 {
            return invalid("bitrate", 0.0, "must be positive (bit/s)");
        }
        if self.rpdo_bytes > 8 {
            return invalid(
                "rpdo_bytes",
                self.rpdo_bytes as f64,
                "a classic frame holds 0..=8 bytes",
            );
        }
        if self.tpdo_bytes > 8 {
            return invalid(
                "tpdo_bytes",
                self.tpdo_bytes as f64,
                "a classic frame holds 0..=8 bytes",
            );
        }
        if !(self.cycle_hz.is_finite() && self.cycle_hz > 0.0) {
            return invalid("cycle_hz", self.cycle_hz, "must be a positive rate in Hz");
        }
        if !(self.heartbeat_period_s.is_finite() && self.heartbeat_period_s >= 0.0) {
            return invalid(
                "heartbeat_period_s",
                self.heartbeat_period_s,
                "must be zero (none) or a positive period in seconds",
            );
        }
        Ok(())
    }

    /// The budget of this configuration.
    pub fn load(&self) -> Result<BusLoad, BusLoadError> {
        self.validate()?;
        let sync_bytes = self.sync_counter as u32;
        let per_cycle = |bits: fn(u32) -> u32| {
            bits(sync_bytes) + self.drives * (bits(self.rpdo_bytes) + bits(self.tpdo_bytes))
        };
        let nominal = per_cycle(frame_bits_nominal);
        let worst = per_cycle(frame_bits_worst);
        let heartbeat_rate = if self.heartbeat_period_s > 0.0 {
            self.drives as f64 / self.heartbeat_period_s
        } else {
            0.0
        };
        let bitrate = self.bitrate as f64;
        Ok(BusLoad {
            bits_per_cycle_nominal: nominal,
            bits_per_cycle_worst: worst,
            load_nominal: (nominal as f64 * self.cycle_hz
                + heartbeat_rate * frame_bits_nominal(1) as f64)
                / bitrate,
            load_worst: (worst as f64 * self.cycle_hz
                + heartbeat_rate * frame_bits_worst(1) as f64)
                / bitrate,
        })
    }

    /// The budget, refused when the worst-case load exceeds `ceiling` (a fraction, e.g. 0.8).
    pub fn check(&self, ceiling: f64) -> Result<BusLoad, BusLoadError> {
        if !(ceiling.is_finite() && ceiling > 0.0) {
            return Err(BusLoadError::Invalid {
                field: "ceiling",
                value: ceiling,
                rule: "must be a positive fraction of the bit rate (e.g. 0.8)",
            });
        }
        let load = self.load()?;
        if load.load_worst > ceiling {
            return Err(BusLoadError::OverCeiling {
                load_percent: load.load_worst * 100.0,
                ceiling_percent: ceiling * 100.0,
                bits_per_cycle: load.bits_per_cycle_worst,
                cycle_hz: self.cycle_hz,
                bitrate: self.bitrate,
                drives: self.drives,
            });
        }
        Ok(load)
    }
}
