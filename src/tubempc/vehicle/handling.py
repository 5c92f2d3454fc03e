"""Handling-limit measurements on the plant: the largest steady lateral acceleration per mu.

Measured by a constant-speed slow ramp steer (a quasi-steady sequence of circles of shrinking
radius): the PID holds the speed while the road-wheel angle rises at `ramp_rate`; the limit is
the largest lateral acceleration reached. `python -m studies.handling --write` (in the
repository) writes the table `tubempc.sim.scenarios` reads.
"""

from __future__ import annotations

from tubempc.vehicle.params import VehicleParams, check_mu, check_positive
from tubempc.vehicle.plant import Plant, PlantState, initial_plant_state
from tubempc.vehicle.speed_pid import SpeedPID, SpeedPIDState, speed_pid_step

MEASURE_MU = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.85, 1.0, 1.2, 1.5)
MEASURE_SPEED = 80.0 / 3.6  # [m/s]


def max_steady_lateral_acceleration(mu: float, v_x: float = MEASURE_SPEED,
                                    params: VehicleParams = VehicleParams(),
                                    ramp_rate: float = 0.004, Ts: float = 0.05) -> float:
    """Largest |a_y| [m/s^2] in a constant-speed ramp steer at `ramp_rate` [rad/s]."""
    check_mu(mu)
    check_positive(v_x, "v_x")
    plant, pid = Plant(params), SpeedPID()
    state, pid_state = initial_plant_state(0.0, 0.0, 0.0, v_x, params), SpeedPIDState()
    best, delta = 0.0, 0.0
    while delta < params.delta_max:
        torque, pid_state = speed_pid_step(pid, pid_state, v_x, state[PlantState.V_X], Ts, params)
        step = plant.step(state, delta, torque, mu, Ts)
        state = step.state
        best = max(best, abs(step.a_y))
        if abs(step.a_y) < 0.8 * best or state[PlantState.V_X] < 0.8 * v_x:
            break  # past the limit: the car slides
        delta += ramp_rate * Ts
    return best
