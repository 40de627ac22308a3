//! Moves and homings in the motion core: each target checked against its axis's soft limits
//! before anything is sent, the axes taken for the operation, one request per axis, each with
//! the deadline past which the axis is not trusted (a triggered run's counterpart is run.rs).

use super::{MotionCore, Ticket, HOME_DEADLINE_SLACK, MOVE_DEADLINE_SLACK, STEP_LOOP};
use crate::hardware::stage::StageError;
use firmware_protocol::message::Request;
use std::time::{Duration, Instant};

impl MotionCore {
    pub(super) fn start_move(
        &mut self,
        ticket: Ticket,
        targets: Vec<(usize, f64)>,
        now: Instant,
    ) -> Result<(), StageError> {
        self.last_motion = now;
        if !self.status.link_up {
            return Err(StageError::LinkDown);
        }
        for &(i, value) in &targets {
            self.check_target(i, value)?;
        }
        self.new_op(ticket, targets.iter().map(|t| t.0).collect(), false);
        for (i, value) in targets {
            let move_id = self.next_move_id();
            let a = &mut self.axes[i];
            let distance = (value - a.status.measured).abs();
            let distance = if distance.is_finite() {
                distance
            } else {
                a.config.soft_max - a.config.soft_min
            };
            let profile = Duration::from_secs_f64(a.config.move_time_s(distance));
            let settle = Duration::from_millis(a.config.settle_ms);
            a.take(
                ticket,
                now,
                Some(now + 2 * profile + MOVE_DEADLINE_SLACK + settle),
                Some(now + profile + STEP_LOOP),
            );
            a.move_id = move_id;
            a.status.setpoint = value;
            let request = Request::Move {
                move_id,
                axis: a.config.firmware_axis,
                target: a.config.to_steps(value),
            };
            self.send(request, Some(ticket), i, now);
        }
        Ok(())
    }

    /// Whether axis `i` may be sent to `value` now: finite, inside its soft limits, trusted
    /// (not `needs_home`) and in no other operation.
    pub(super) fn check_target(&self, i: usize, value: f64) -> Result<(), StageError> {
        let a = self.axes.get(i).ok_or(StageError::Shutdown)?;
        let c = &a.config;
        if !value.is_finite() {
            return Err(StageError::NotFinite { axis: c.axis });
        }
        if value < c.soft_min || value > c.soft_max {
            return Err(StageError::SoftLimit {
                axis: c.axis,
                value,
                min: c.soft_min,
                max: c.soft_max,
            });
        }
        if a.status.needs_home {
            return Err(StageError::NeedsHome { axis: c.axis });
        }
        if a.op.is_some() {
            return Err(StageError::Busy { axis: c.axis });
        }
        Ok(())
    }

    pub(super) fn start_home(
        &mut self,
        ticket: Ticket,
        axes: Vec<usize>,
        now: Instant,
    ) -> Result<(), StageError> {
        self.last_motion = now;
        if !self.status.link_up {
            return Err(StageError::LinkDown);
        }
        for &i in &axes {
            let a = self.axes.get(i).ok_or(StageError::Shutdown)?;
            if a.op.is_some() {
                return Err(StageError::Busy {
                    axis: a.config.axis,
                });
            }
        }
        self.new_op(ticket, axes.clone(), true);
        for i in axes {
            let move_id = self.next_move_id();
            let a = &mut self.axes[i];
            let travel = (a.config.soft_max - a.config.soft_min).abs() * 2.0;
            let search = Duration::from_secs_f64(a.config.move_time_s(travel));
            // A homing's length is unknown: the heartbeat finds a lost HomingDone.
            a.take(
                ticket,
                now,
                Some(now + 4 * search + HOME_DEADLINE_SLACK),
                None,
            );
            a.move_id = move_id;
            let request = Request::Home {
                move_id,
                axis: a.config.firmware_axis,
            };
            self.send(request, Some(ticket), i, now);
        }
        Ok(())
    }
}
