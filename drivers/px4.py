"""What the two PX4 drivers (``mavlink``, ``mavsdk``) share: the keys of their tables."""

from __future__ import annotations

from agentd.control.keys import Float, Int, Str, Vec3, key, settings

__all__ = ["PX4Settings"]


@settings("driver.px4")
class PX4Settings:
    """Common part of tables ``[driver.mavlink]`` and ``[driver.mavsdk]``: a PX4 vehicle in
    offboard velocity control."""

    url: Str = key("udpin:127.0.0.1:14540", min_length=1, doc="where the vehicle's offboard link is (see the README for the forms)")
    sysid: Int = key(1, ge=1, le=255, doc="the vehicle's MAVLink system id")
    compid: Int = key(1, ge=1, le=255, doc="the autopilot's component id")
    origin_enu_m: Vec3 = key((0.0, 0.0, 0.0), unit="m", doc="the vehicle's local NED origin in world ENU")
    takeoff_altitude_m: Float = key(0.0, ge=0, unit="m", doc="climb to this world z at start; 0 = the agent's start z in the mission")
    climb_speed_m_s: Float = key(0.5, gt=0, unit="m/s", doc="vertical speed of the take-off climb")
    setpoint_rate_hz: Float = key(20.0, ge=2, unit="Hz", doc="rate of the setpoint stream; PX4 needs >= 2")
    heartbeat_timeout_s: Float = key(1.0, gt=0, unit="s", doc="no heartbeat for this long: the driver reports unhealthy")
    connect_timeout_s: Float = key(15.0, gt=0, unit="s", doc="wait this long for the first heartbeat")
    command_timeout_s: Float = key(0.5, ge=0, unit="s", doc="a velocity older than this is replaced by zero in the stream; 0 = never")
