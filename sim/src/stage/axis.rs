//! One simulated stepper axis: a trapezoidal velocity profile (vmax, amax), a home switch at
//! physical position 0, limit switches just past the travel, optional backlash between motor and
//! load, and an injectable stall. Positions are steps. The device's own coordinate is the
//! physical one minus an offset that is unknown (random) until the axis is homed.

/// Static description of an axis, as the firmware reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisSpec {
    pub name: &'static str,
    /// firmware_protocol::message::axis_kind.
    pub kind: u8,
    /// Steps per degree or mm.
    pub steps_per_unit: f64,
    pub min_steps: i32,
    pub max_steps: i32,
    /// Steps per second.
    pub max_velocity: f64,
    /// Steps per second squared.
    pub max_accel: f64,
    /// Homing speed, steps per second.
    pub home_velocity: f64,
    /// Play between motor and load, steps.
    pub backlash: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    Idle,
    /// Moving to `target` (device coordinates).
    Moving {
        move_id: u16,
        target: f64,
        stopping: bool,
    },
    Homing {
        move_id: u16,
    },
}

/// Something the axis did during a tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AxisEvent {
    Done { move_id: u16, position: i32 },
    Stopped { move_id: u16, position: i32 },
    Homed { move_id: u16 },
    LimitHit { move_id: u16, position: i32 },
    Stalled { move_id: u16, position: i32 },
}

#[derive(Debug, Clone)]
pub struct StepperAxis {
    pub spec: AxisSpec,
    /// Motor position, physical steps (home switch at 0).
    motor: f64,
    /// Load position after backlash, physical steps.
    load: f64,
    velocity: f64,
    /// Physical position of device coordinate 0.
    offset: f64,
    pub homed: bool,
    pub motion: Motion,
    /// Injected: the motor no longer turns.
    pub stall_injected: bool,
    /// Where the driver believes the motor is while stalled (steps it has issued).
    commanded: f64,
}

/// Difference between issued steps and the encoder that counts as a stall.
const STALL_THRESHOLD: f64 = 20.0;

impl StepperAxis {
    /// An axis at physical position `physical`, not homed; its device coordinate starts at 0
    /// wherever it is.
    pub fn new(spec: AxisSpec, physical: f64) -> StepperAxis {
        StepperAxis {
            spec,
            motor: physical,
            load: physical,
            velocity: 0.0,
            offset: physical,
            homed: false,
            motion: Motion::Idle,
            stall_injected: false,
            commanded: physical,
        }
    }

    /// Device-coordinate position of the load (what the encoder reports).
    pub fn measured(&self) -> f64 {
        self.load - self.offset
    }

    /// Physical position of the load (ground truth).
    pub fn physical(&self) -> f64 {
        self.load
    }

    pub fn setpoint(&self) -> f64 {
        match self.motion {
            Motion::Moving { target, .. } => target,
            _ => self.motor - self.offset,
        }
    }

    pub fn is_moving(&self) -> bool {
        self.motion != Motion::Idle
    }

    pub fn start_move(&mut self, move_id: u16, target: f64) {
        self.commanded = self.motor;
        self.motion = Motion::Moving {
            move_id,
            target,
            stopping: false,
        };
    }

    pub fn start_home(&mut self, move_id: u16) {
        self.commanded = self.motor;
        self.homed = false;
        self.motion = Motion::Homing { move_id };
    }

    /// Decelerates to a stop at amax.
    pub fn stop(&mut self) {
        if let Motion::Moving { move_id, .. } | Motion::Homing { move_id } = self.motion {
            let v = self.velocity;
            let d = v * v / (2.0 * self.spec.max_accel);
            let stop_at = self.motor - self.offset + d * v.signum();
            self.motion = Motion::Moving {
                move_id,
                target: stop_at,
                stopping: true,
            };
        }
    }

    /// Stops dead (emergency stop); the axis is no longer trusted to be homed.
    pub fn halt(&mut self) -> Option<u16> {
        let id = match self.motion {
            Motion::Moving { move_id, .. } | Motion::Homing { move_id } => Some(move_id),
            Motion::Idle => None,
        };
        self.motion = Motion::Idle;
        self.velocity = 0.0;
        if id.is_some() {
            self.homed = false;
        }
        id
    }

    /// Advances the physics by `dt` seconds.
    pub fn tick(&mut self, dt: f64) -> Option<AxisEvent> {
        let a = self.spec.max_accel;
        let (desired, finishing) = match self.motion {
            Motion::Idle => return None,
            Motion::Homing { .. } => {
                let toward = if self.motor > 0.0 { -1.0 } else { 1.0 };
                (toward * self.spec.home_velocity, None)
            }
            Motion::Moving { target, .. } => {
                // The profile runs on the steps the driver issues; a stalled motor ignores them.
                // The fastest speed at the step's end from which a full deceleration still
                // stops on the target, the step's own path (at the mean of the two speeds)
                // included: d = (v0 + v1) dt / 2 + v1^2 / 2a, solved for v1. The speed's law
                // sqrt(2 a d) at the step's start, integrated at the step's end speed, ran
                // each move some 3 ms short of the trapezoid the daemon's bounds assume.
                let d = target + self.offset - self.commanded;
                let v0 = self.velocity * d.signum();
                let b = 0.5 * dt;
                let c = 0.5 * v0 * dt - d.abs();
                let v1 = a * (-b + (b * b - 2.0 * c / a).max(0.0).sqrt());
                let v = d.signum() * self.spec.max_velocity.min(v1.max(0.0));
                (v, Some(target + self.offset))
            }
        };
        let dv = (desired - self.velocity).clamp(-a * dt, a * dt);
        let before = self.commanded;
        let motor_before = self.motor;
        let v_before = self.velocity;
        self.velocity += dv;
        // The mean speed over the step: exact for the constant acceleration within it.
        let mut next = self.commanded + 0.5 * (v_before + self.velocity) * dt;
        let mut arrived = false;
        if let Some(goal) = finishing {
            // Arrived, or about to overshoot: land on the target. Within a hundredth of a
            // step and slow is there (the last step's pulse is the arrival).
            let crossed = (goal - before).signum() != (goal - next).signum();
            if crossed || ((goal - next).abs() < 0.01 && self.velocity.abs() < 2.0 * a * dt) {
                next = goal;
                arrived = true;
            }
        }
        self.commanded = next;
        if !self.stall_injected {
            self.motor = next;
        }
        self.update_load();
        let move_id = match self.motion {
            Motion::Moving { move_id, .. } | Motion::Homing { move_id } => move_id,
            Motion::Idle => 0,
        };
        // Stall: the driver has issued steps the encoder never saw.
        if (self.commanded - self.motor).abs() > STALL_THRESHOLD {
            self.halt();
            self.homed = false;
            self.commanded = self.motor;
            return Some(AxisEvent::Stalled {
                move_id,
                position: self.measured().round() as i32,
            });
        }
        if let Motion::Homing { move_id } = self.motion {
            if motor_before.signum() != self.motor.signum() || self.motor == 0.0 {
                // The switch trips at physical 0: that is now device 0.
                self.motor = 0.0;
                self.commanded = 0.0;
                self.motion = Motion::Idle;
                self.velocity = 0.0;
                self.offset = self.motor;
                self.load = self.motor;
                self.homed = true;
                return Some(AxisEvent::Homed { move_id });
            }
        }
        // Limit switches sit one step outside the travel (physical coordinates when homed).
        let lo = self.spec.min_steps as f64 - 1.0;
        let hi = self.spec.max_steps as f64 + 1.0;
        if self.motor < lo || self.motor > hi {
            self.motor = self.motor.clamp(lo, hi);
            self.load = self.motor;
            self.halt();
            return Some(AxisEvent::LimitHit {
                move_id,
                position: self.measured().round() as i32,
            });
        }
        if arrived {
            self.velocity = 0.0;
            let stopping = matches!(self.motion, Motion::Moving { stopping: true, .. });
            self.motion = Motion::Idle;
            let position = self.measured().round() as i32;
            return Some(if stopping {
                AxisEvent::Stopped { move_id, position }
            } else {
                AxisEvent::Done { move_id, position }
            });
        }
        None
    }

    fn update_load(&mut self) {
        let half = 0.5 * self.spec.backlash;
        if self.motor - self.load > half {
            self.load = self.motor - half;
        } else if self.load - self.motor > half {
            self.load = self.motor + half;
        }
    }
}

/// Time (s) a trapezoidal move of `distance` steps takes at `vmax`, `amax`.
pub fn move_time(distance: f64, vmax: f64, amax: f64) -> f64 {
    let d = distance.abs();
    let d_ramp = vmax * vmax / amax;
    if d <= d_ramp {
        2.0 * (d / amax).sqrt()
    } else {
        2.0 * vmax / amax + (d - d_ramp) / vmax
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> AxisSpec {
        AxisSpec {
            name: "t",
            kind: 0,
            steps_per_unit: 100.0,
            min_steps: -5000,
            max_steps: 5000,
            max_velocity: 2000.0,
            max_accel: 10000.0,
            home_velocity: 1000.0,
            backlash: 0.0,
        }
    }

    fn run(axis: &mut StepperAxis, limit_s: f64) -> (Option<AxisEvent>, f64) {
        let dt = 1e-4;
        let mut t = 0.0;
        while t < limit_s {
            t += dt;
            if let Some(e) = axis.tick(dt) {
                return (Some(e), t);
            }
        }
        (None, t)
    }

    #[test]
    fn homing_then_move_follows_the_trapezoid() {
        let mut axis = StepperAxis::new(spec(), 1234.0);
        axis.start_home(1);
        let (e, _) = run(&mut axis, 5.0);
        assert_eq!(e, Some(AxisEvent::Homed { move_id: 1 }));
        assert!(axis.homed && axis.measured().abs() < 1e-9);
        axis.start_move(2, 3000.0);
        let (e, t) = run(&mut axis, 5.0);
        assert_eq!(
            e,
            Some(AxisEvent::Done {
                move_id: 2,
                position: 3000
            })
        );
        let ideal = move_time(3000.0, 2000.0, 10000.0);
        assert!((t - ideal).abs() < 0.01, "{t} vs {ideal}");
    }

    /// The moves a sweep makes take the trapezoid's time, neither less (a sweep would beat
    /// the bound it is measured against) nor more, to within half a millisecond (two or three
    /// of the firmware's 0.2 ms loop steps), at the default rig's profiles.
    #[test]
    fn short_moves_take_the_trapezoid_time() {
        let rig = super::super::firmware::default_axes();
        for spec in [rig[0], rig[4]] {
            for distance in [1.0, 10.0, 80.0, 250.0, 3000.0, 7000.0] {
                let mut axis = StepperAxis::new(spec, 0.0);
                axis.start_move(1, distance);
                let dt = 2e-4;
                let mut t = 0.0;
                let event = loop {
                    t += dt;
                    if let Some(e) = axis.tick(dt) {
                        break e;
                    }
                    assert!(t < 5.0, "{distance} steps never arrived");
                };
                assert!(matches!(event, AxisEvent::Done { .. }), "{event:?}");
                let ideal = move_time(distance, spec.max_velocity, spec.max_accel);
                assert!(
                    (t - ideal).abs() <= 0.5e-3,
                    "{} {distance} steps: {:.2} ms against the trapezoid's {:.2}",
                    spec.name,
                    t * 1e3,
                    ideal * 1e3
                );
            }
        }
    }

    #[test]
    fn stall_is_detected() {
        let mut axis = StepperAxis::new(spec(), 0.0);
        axis.start_move(3, 2000.0);
        run(&mut axis, 0.05);
        axis.stall_injected = true;
        let (e, _) = run(&mut axis, 1.0);
        assert!(
            matches!(e, Some(AxisEvent::Stalled { move_id: 3, .. })),
            "{e:?}"
        );
        assert!(!axis.homed && !axis.is_moving());
    }

    #[test]
    fn backlash_shows_on_reversal() {
        let mut axis = StepperAxis::new(
            AxisSpec {
                backlash: 10.0,
                ..spec()
            },
            0.0,
        );
        axis.start_move(1, 1000.0);
        run(&mut axis, 2.0);
        let forward = axis.measured();
        axis.start_move(2, 0.0);
        run(&mut axis, 2.0);
        // The load lags the motor by half the play in the direction of travel.
        assert!((forward - 995.0).abs() < 1e-9, "{forward}");
        assert!((axis.measured() - 5.0).abs() < 1e-9, "{}", axis.measured());
    }
}
