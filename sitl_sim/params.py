"""A small read-only parameter set per flavour, so ground stations finish their parameter load.

Owns the names and values a vehicle reports over the MAVLink parameter protocol
(PARAM_REQUEST_LIST / PARAM_REQUEST_READ -> PARAM_VALUE). The values mirror the
simulator's configuration (failsafe timeouts and actions, takeoff and RTL altitudes,
fence), in each autopilot's own names, units and MAV_PARAM_TYPEs, and the state
machine in ``autopilot.py`` behaves as they say. They are read-only: PARAM_SET is answered
with the unchanged value, which is how a ground station sees a refused set.
"""

from __future__ import annotations

from sitl_sim.config import FailsafeConfig

__all__ = ["INT8", "INT16", "INT32", "REAL32", "parameters"]

REAL32 = 9  # MAV_PARAM_TYPE_REAL32
INT32 = 6  # MAV_PARAM_TYPE_INT32
INT16 = 4  # MAV_PARAM_TYPE_INT16 (ArduPilot AP_Int16)
INT8 = 2  # MAV_PARAM_TYPE_INT8 (ArduPilot AP_Int8)

# Enum values from PX4-Autopilot src/modules/commander/commander_params.yaml (COM_OBL_RC_ACT,
# NAV_DLL_ACT) and ArduPilot ArduCopter/Parameters.cpp (FS_GCS_ENABLE).
_PX4_OBL_ACTION = {"hold": 5, "land": 4, "rtl": 3}  # COM_OBL_RC_ACT values
_PX4_DLL_ACTION = {"disabled": 0, "hold": 1, "rtl": 2, "land": 3}  # NAV_DLL_ACT values
_ARDUPILOT_GCS_ACTION = {"disabled": 0, "rtl": 1, "land": 5}  # FS_GCS_ENABLE values
_PX4_GF_ACTION = {"hold": 2, "rtl": 3, "land": 5}  # GF_ACTION values
_ARDUPILOT_FENCE_ACTION = {"rtl": 1, "land": 2, "hold": 4}  # FENCE_ACTION (4 = brake)


def parameters(flavour: str, system_id: int, fs: FailsafeConfig) -> list[tuple[str, float, int]]:
    """(name, value, MAV_PARAM_TYPE) in the order they are listed."""
    if flavour == "px4":
        return [
            ("MAV_SYS_ID", float(system_id), INT32),
            ("COM_OF_LOSS_T", fs.px4_offboard_loss_s, REAL32),
            ("COM_OBL_RC_ACT", float(_PX4_OBL_ACTION[fs.px4_offboard_loss_action]), INT32),
            ("COM_DL_LOSS_T", float(fs.px4_dl_loss_s), INT32),
            ("NAV_DLL_ACT", float(_PX4_DLL_ACTION[fs.px4_dl_loss_action]), INT32),
            ("COM_FAIL_ACT_T", fs.px4_fail_act_s, REAL32),
            ("COM_DLL_EXCEPT", float(fs.px4_dll_except), INT32),
            ("COM_DISARM_PRFLT", fs.disarm_preflight_s, REAL32),
            ("MIS_TAKEOFF_ALT", fs.takeoff_alt_m, REAL32),
            ("RTL_RETURN_ALT", fs.rtl_alt_m, REAL32),
            ("GF_MAX_HOR_DIST", fs.geofence_radius_m or 0.0, REAL32),
            ("GF_MAX_VER_DIST", fs.geofence_max_alt_m or 0.0, REAL32),
            ("GF_ACTION", float(_PX4_GF_ACTION[fs.geofence_action]), INT32),
            ("MPC_XY_CRUISE", fs.cruise_speed_m_s, REAL32),
        ]
    fence_on = fs.geofence_radius_m is not None or fs.geofence_max_alt_m is not None
    return [
        ("SYSID_THISMAV", float(system_id), INT32),
        ("GUID_TIMEOUT", fs.ardupilot_guided_timeout_s, REAL32),
        ("FS_GCS_ENABLE", float(_ARDUPILOT_GCS_ACTION[fs.ardupilot_gcs_failsafe]), INT8),
        ("FS_GCS_TIMEOUT", fs.ardupilot_gcs_timeout_s, REAL32),
        ("SYSID_MYGCS", float(fs.ardupilot_gcs_system_id), INT16),
        ("RTL_ALT", fs.rtl_alt_m * 100.0, INT32),  # centimetres
        ("FENCE_ENABLE", 1.0 if fence_on else 0.0, INT32),
        ("FENCE_RADIUS", fs.geofence_radius_m or 0.0, REAL32),
        ("FENCE_ALT_MAX", fs.geofence_max_alt_m or 0.0, REAL32),
        ("FENCE_ACTION", float(_ARDUPILOT_FENCE_ACTION[fs.geofence_action]), INT32),
        ("WPNAV_SPEED", fs.cruise_speed_m_s * 100.0, REAL32),  # cm/s
        ("DISARM_DELAY", fs.disarm_preflight_s, INT32),
    ]
