//! Motion model of one simulated stage, in drive counts.
//!
//! Two parts: a set-point generator that moves the commanded position toward the goal within the
//! velocity and acceleration limits (braking so it does not overshoot), and a first-order lag
//! between commanded and measured position (the servo loop and the mechanics), so the measured
//! position trails the target the way a real stage does.

/// Where the set-point generator is heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Goal {
    /// Follow this position (counts) moving at `velocity` (counts/s, the feed-forward of a moving
    /// reference; 0 for a fixed target).
    Track { position: f64, velocity: f64 },
    /// Decelerate to rest at the acceleration limit (quick stop, halt, fault reaction).
    Stop,
    /// Power stage off: nothing moves.
    Off,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motion {
    /// Commanded (demand) position and velocity, counts and counts/s.
    pub demand: f64,
    pub demand_velocity: f64,
    /// Acceleration of the demand over the last step, counts/s².
    pub demand_acceleration: f64,
    /// Measured position and velocity.
    pub actual: f64,
    pub actual_velocity: f64,
    /// Limits, counts/s and counts/s².
    pub max_velocity: f64,
    pub max_acceleration: f64,
    /// Lag time constant of measured behind demand, seconds (0: no lag).
    pub lag: f64,
}

impl Motion {
    pub fn new(position: f64, max_velocity: f64, max_acceleration: f64, lag: f64) -> Motion {
        Motion {
            demand: position,
            demand_velocity: 0.0,
            demand_acceleration: 0.0,
            actual: position,
            actual_velocity: 0.0,
            max_velocity,
            max_acceleration,
            lag,
        }
    }

    /// Place the stage at `position` at rest (homing sets the reference this way).
    pub fn set_position(&mut self, position: f64) {
        self.demand = position;
        self.actual = position;
        self.demand_velocity = 0.0;
        self.actual_velocity = 0.0;
    }

    /// Whether demand and measured position are at rest.
    pub fn at_rest(&self) -> bool {
        self.demand_velocity == 0.0 && self.actual_velocity.abs() < 1.0
    }

    /// Advance by `dt` seconds toward `goal`.
    pub fn step(&mut self, dt: f64, goal: Goal) {
        if dt <= 0.0 {
            return;
        }
        let a_step = self.max_acceleration * dt;
        let v_before = self.demand_velocity;
        match goal {
            Goal::Off => {
                self.demand = self.actual;
                self.demand_velocity = 0.0;
                self.demand_acceleration = 0.0;
                self.actual_velocity = 0.0;
                return;
            }
            Goal::Stop => {
                let v = self.demand_velocity;
                self.demand_velocity = if v.abs() <= a_step {
                    0.0
                } else {
                    v - a_step * v.signum()
                };
            }
            Goal::Track { position, velocity } => {
                let error = position - self.demand;
                // On top of the reference's own velocity: the fastest speed from which we can
                // still brake to the target, or the speed that closes the gap in this step.
                let braking = (2.0 * self.max_acceleration * error.abs()).sqrt();
                let closing = error.abs() / dt;
                let wanted = (velocity + error.signum() * braking.min(closing))
                    .clamp(-self.max_velocity, self.max_velocity);
                let dv = (wanted - self.demand_velocity).clamp(-a_step, a_step);
                self.demand_velocity += dv;
            }
        }
        self.demand += self.demand_velocity * dt;
        self.demand_acceleration = (self.demand_velocity - v_before) / dt;
        if let Goal::Track { position, velocity } = goal {
            // Land exactly on a fixed target reached at rest, instead of dithering around it.
            if velocity == 0.0
                && (position - self.demand).abs() < 1e-6
                && self.demand_velocity.abs() <= a_step
            {
                self.demand = position;
                self.demand_velocity = 0.0;
            }
        }
        let before = self.actual;
        if self.lag > 0.0 {
            let alpha = 1.0 - (-dt / self.lag).exp();
            self.actual += (self.demand - self.actual) * alpha;
        } else {
            self.actual = self.demand;
        }
        if (self.demand - self.actual).abs() < 1e-3 && self.demand_velocity == 0.0 {
            self.actual = self.demand;
        }
        self.actual_velocity = (self.actual - before) / dt;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.000_25;

    fn run(m: &mut Motion, goal: Goal, seconds: f64) -> (f64, f64) {
        let mut vmax: f64 = 0.0;
        let mut amax: f64 = 0.0;
        let steps = (seconds / DT).round() as usize;
        for _ in 0..steps {
            let v0 = m.demand_velocity;
            m.step(DT, goal);
            vmax = vmax.max(m.demand_velocity.abs());
            amax = amax.max(((m.demand_velocity - v0) / DT).abs());
        }
        (vmax, amax)
    }

    #[test]
    fn step_move_respects_limits_and_arrives() {
        let mut m = Motion::new(0.0, 10_000.0, 100_000.0, 0.002);
        let (vmax, amax) = run(
            &mut m,
            Goal::Track {
                position: 5_000.0,
                velocity: 0.0,
            },
            1.0,
        );
        assert!(vmax <= 10_000.0 + 1e-6, "{vmax}");
        assert!(amax <= 100_000.0 * (1.0 + 1e-9), "{amax}");
        assert_eq!(m.demand, 5_000.0);
        assert!((m.actual - 5_000.0).abs() < 1e-3);
    }

    #[test]
    fn measured_trails_a_ramp() {
        let mut m = Motion::new(0.0, 100_000.0, 1_000_000.0, 0.003);
        // A ramp at 5000 counts/s: after settling, the demand follows it and measured lags by
        // about v * tau.
        let mut target = 0.0;
        for _ in 0..4000 {
            target += 5_000.0 * DT;
            m.step(
                DT,
                Goal::Track {
                    position: target,
                    velocity: 5_000.0,
                },
            );
        }
        let lag = target - m.actual;
        assert!(
            lag > 5_000.0 * 0.003 * 0.8 && lag < 5_000.0 * 0.003 * 1.5,
            "{lag}"
        );
    }

    #[test]
    fn stop_decelerates_at_the_limit() {
        let mut m = Motion::new(0.0, 10_000.0, 100_000.0, 0.0);
        run(
            &mut m,
            Goal::Track {
                position: 1e9,
                velocity: 0.0,
            },
            0.5,
        );
        assert!((m.demand_velocity - 10_000.0).abs() < 1e-6);
        // From 10 000 counts/s at 100 000 counts/s²: 0.1 s to rest.
        run(&mut m, Goal::Stop, 0.09);
        assert!(m.demand_velocity > 0.0);
        run(&mut m, Goal::Stop, 0.02);
        assert_eq!(m.demand_velocity, 0.0);
        assert!(m.at_rest());
    }
}
