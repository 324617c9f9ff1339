"""Vehicle profiles (``vehicles/*.yaml``): the limits the controller and the world respect."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from .types import Int, NonNeg, Num, Pos, Section, Str


class FailsafeConfig(Section):
    """The autopilot's own reactions, which ``swarmctl fly`` sets as PX4 parameters before arming
    (docs/safety.md). They act when swarmctl cannot: a cut link, a dead ground station."""

    offboard_loss_timeout: Annotated[Num, Field(gt=0, le=60)] = 1.0
    """s without a setpoint before the vehicle leaves Offboard (COM_OF_LOSS_T)."""
    offboard_loss_action: Literal["hold", "land", "return"] = "hold"
    """COM_OBL_RC_ACT: 5 Hold, 4 Land, 3 Return."""
    link_loss_timeout: Annotated[Int, Field(ge=5, le=300)] = 5
    """s without a ground-station HEARTBEAT before the link-loss action (COM_DL_LOSS_T; PX4's minimum is 5)."""
    link_loss_action: Literal["disabled", "hold", "return", "land"] = "land"
    """NAV_DLL_ACT: 0, 1, 2, 3. With ``hold`` offboard loss, this is the "Hold, then Land" of a dead link."""
    low_battery_action: Literal["warning", "return", "land"] = "land"
    """COM_LOW_BAT_ACT at the critical level (0, 1, 2)."""
    geofence_action: Literal["warning", "hold", "return", "land"] = "hold"
    """GF_ACTION on a breach (1, 2, 3, 5); swarmctl then lands a vehicle that left the formation."""

    def px4_params(self) -> dict[str, int | float]:
        """The PX4 parameters (name -> value) that realise this configuration."""
        return {
            "COM_OF_LOSS_T": float(self.offboard_loss_timeout),
            "COM_OBL_RC_ACT": {"hold": 5, "land": 4, "return": 3}[self.offboard_loss_action],
            "COM_DL_LOSS_T": self.link_loss_timeout,
            "NAV_DLL_ACT": {"disabled": 0, "hold": 1, "return": 2, "land": 3}[self.link_loss_action],
            "COM_LOW_BAT_ACT": {"warning": 0, "return": 1, "land": 2}[self.low_battery_action],
            "GF_ACTION": {"warning": 1, "hold": 2, "return": 3, "land": 5}[self.geofence_action],
        }


class VehicleProfile(Section):
    """One airframe's limits and preferences.

    ``max_speed`` (m/s) and ``max_accel`` (m/s^2) are horizontal; ``velocity_time_constant`` (s) is
    the first-order time constant of the autopilot's velocity loop; ``setpoint`` the preferred
    setpoint kind; ``altitude`` (m) the default flight altitude; ``span`` (m) the airframe's size.
    """

    name: Str
    autopilot: Literal["px4", "ardupilot", "crazyflie"]
    max_speed: Pos
    max_accel: Pos
    velocity_time_constant: Pos
    setpoint: Literal["acceleration", "velocity"]
    altitude: Pos
    span: Annotated[Pos, Field(le=20)] = 0.5
    """m: the airframe's largest size, propeller tip to tip; two vehicles whose centres come closer than this
    touch. ``safety.min_separation`` defaults to twice it (docs/safety.md)."""
    px4_acceleration: Literal["raw", "velocity_target"] = "raw"
    """How a PX4 vehicle is sent an acceleration: ``raw``, the acceleration alone as PX4's feed-forward (3387:
    what the built-in emulator flies exactly, a double integrator), or ``velocity_target``, a velocity target
    integrating it with the acceleration (and ``linear_drag``) as feed-forward, closed by PX4's velocity loop
    (3331: real airframes, whose drag an acceleration alone leaves uncorrected; swarmctl.link.autopilot.Px4)."""
    accel_lag: Annotated[NonNeg, Field(le=5)] = 0.0
    """s: how late a PX4 vehicle realises an acceleration (its tilt takes time); its velocity targets are led
    by this much (swarmctl.link.autopilot.Px4). 0: at once (the built-in emulator's feed-forward)."""
    linear_drag: Annotated[NonNeg, Field(le=10)] = 0.0
    """1/s: the airframe's linear drag per unit mass (deceleration per m/s of speed), added to a PX4 vehicle's
    acceleration feed-forward so that its velocity loop need not integrate it away (PX4 SIH: SIH_KDV / SIH_MASS
    = 1 /s; the built-in emulator: 0)."""
    description: Str | None = None
    link: Literal["pymavlink", "mavsdk"] = "pymavlink"
    """How ``swarmctl fly`` drives arming, takeoff, Offboard and landing: swarmctl's own COMMAND_LONGs, or
    MAVSDK's Action and Offboard plugins (``swarmctl.link.mavsdk_backend``, docs/flying.md); telemetry, the
    swarm messages and the setpoints stay on swarmctl's pymavlink link either way. The mission's
    ``vehicles.link`` and a ``vehicles.fleet`` entry's ``link`` win over this."""
    failsafe: FailsafeConfig | None = FailsafeConfig()
    """None: swarmctl leaves the autopilot's failsafe parameters as they are."""
