//! The axes of the built-in simulated rig (scheim-sim's default firmware), as a config would
//! describe them: 400 steps per degree for the four rotations, 1000 steps per mm for the sensor
//! distance, whose home switch sits at z'_o = 140 mm.

use super::stage::AxisConfig;
use crate::optics::Axis;

pub fn sim_rig_axes() -> Vec<AxisConfig> {
    let rotary = |axis, firmware_axis| AxisConfig {
        axis,
        firmware_axis,
        steps_per_unit: 400.0,
        home_position: 0.0,
        soft_min: -15.0,
        soft_max: 15.0,
        max_velocity: 20.0,
        max_accel: 100.0,
        settle_ms: 5,
    };
    vec![
        rotary(Axis::LensTilt, 0),
        rotary(Axis::LensSwing, 1),
        rotary(Axis::SensorTilt, 2),
        rotary(Axis::SensorSwing, 3),
        AxisConfig {
            axis: Axis::SensorDistance,
            firmware_axis: 4,
            steps_per_unit: 1000.0,
            home_position: 140.0,
            soft_min: 145.0,
            soft_max: 195.0,
            max_velocity: 20.0,
            max_accel: 100.0,
            settle_ms: 5,
        },
    ]
}
