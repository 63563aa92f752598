"""The simulated board's parameters: ArduSub 4.6's defaults for what it models, stored as the
board stores them (float32 values with a MAV_PARAM_TYPE), its full parameter list, and the
PARAM_SET / PARAM_VALUE rules -- as measured on ArduSub 4.6.0-dev SITL (frame vectored, issue 12):

* defaults: ``FS_PILOT_INPUT = 2``, ``FS_GCS_ENABLE = 2`` and no ``FS_GCS_TIMEOUT`` (this
  ArduSub's GCS failsafe timeout is the compiled-in 2.5 s); ``SERVO1..6_FUNCTION = 33..38``
  (Motor1..6), ``SERVO7 = 0``, ``SERVO8 = 7`` (mount tilt), ``SERVO9 = 59`` (RCIN9, lights);
  ``SERVO10`` read 1500 us at boot (its function was not recorded: modelled as a mount output,
  6, which sits at its trim);
* the list holds 1363 parameters: the modelled ones, then the names of ArduPilot parameter
  groups the twin does not model (value 0; only their names, count and order matter: a GCS
  that reads the list sees a board of ArduSub's size, at ArduSub's pace);
* a PARAM_VALUE that answers a read by name carries ``param_index`` 65535 and the full count;
  one of the list (or a read by index) carries its index;
* an integer parameter set to 51.7 becomes 51 (truncation, as ``AP_Param`` casts).

Parameters persist across a reboot (ArduPilot saves on PARAM_SET); the board keeps one table.
"""
from __future__ import annotations

import math
import os

os.environ.setdefault("MAVLINK20", "1")
import numpy as np  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

# ArduSub parameter types as the board reports them.
_I8, _I16, _I32, _R32 = (mavlink2.MAV_PARAM_TYPE_INT8, mavlink2.MAV_PARAM_TYPE_INT16,
                         mavlink2.MAV_PARAM_TYPE_INT32, mavlink2.MAV_PARAM_TYPE_REAL32)
NO_INDEX = 65535                        # param_index of a reply to a read by name
ARDUSUB_PARAM_COUNT = 1363              # ArduSub 4.6.0-dev SITL, frame vectored (measured)


def default_params(*, fs_gcs_timeout: bool = False) -> dict[str, tuple[float, int]]:
    """ArduSub defaults for the parameters the board models: name -> (value, MAV_PARAM_TYPE).
    ``fs_gcs_timeout``: the board has the FS_GCS_TIMEOUT parameter (newer builds; 5 s)."""
    p: dict[str, tuple[float, int]] = {
        "SYSID_THISMAV": (1, _I16),
        "SYSID_MYGCS": (255, _I16),
        "FS_PILOT_INPUT": (2, _I8),
        "FS_PILOT_TIMEOUT": (3.0, _R32),
        "FS_GCS_ENABLE": (2, _I8),
        "RC_OVERRIDE_TIME": (3.0, _R32),
        "BARO_SPEC_GRAV": (1.0, _R32),
        "SCHED_LOOP_RATE": (400, _I16),
        "FRAME_CONFIG": (1, _I8),
    }
    if fs_gcs_timeout:
        p["FS_GCS_TIMEOUT"] = (5.0, _R32)
    functions = {1: 33, 2: 34, 3: 35, 4: 36, 5: 37, 6: 38, 7: 0, 8: 7, 9: 59, 10: 6}
    for n in range(1, 17):
        p[f"SERVO{n}_FUNCTION"] = (functions.get(n, 0), _I16)
        p[f"SERVO{n}_MIN"] = (1100, _I16)
        p[f"SERVO{n}_TRIM"] = (1500, _I16)
        p[f"SERVO{n}_MAX"] = (1900, _I16)
        p[f"SERVO{n}_REVERSED"] = (0, _I8)
    return p


def _unmodelled_names() -> list[str]:
    """Names of ArduPilot parameters (ArduSub's groups) the twin does not model, in a fixed order."""
    names: list[str] = []
    for n in range(17, 33):
        names += [f"SERVO{n}_{k}" for k in ("MIN", "MAX", "TRIM", "REVERSED", "FUNCTION")]
    names += ["SERVO_RATE", "SERVO_DSHOT_RATE", "SERVO_DSHOT_ESC", "SERVO_GPIO_MASK", "SERVO_RC_FS_MSK",
              "SERVO_32_ENABLE"]
    names += [f"SERVO_BLH_{k}" for k in ("MASK", "AUTO", "TEST", "TMOUT", "TRATE", "DEBUG", "OTYPE", "PORT",
                                         "POLES", "REMASK", "3DMASK", "BDMASK", "RVMASK")]
    for n in range(1, 17):
        names += [f"RC{n}_{k}" for k in ("MIN", "TRIM", "MAX", "REVERSED", "DZ", "OPTION")]
    names += ["RC_OPTIONS", "RC_PROTOCOLS", "RC_FS_TIMEOUT", "RC_SPEED"]
    for n in range(16):
        names += [f"BTN{n}_FUNCTION", f"BTN{n}_SFUNCTION"]
    names += ["JS_GAIN_DEFAULT", "JS_GAIN_MAX", "JS_GAIN_MIN", "JS_GAIN_STEPS", "JS_LIGHTS_STEPS", "JS_THR_GAIN",
              "JS_CAM_TILT_STEP", "JS_OPTIONS", "THR_DZ", "SURFACE_DEPTH", "SURFACE_MAX_THR", "PILOT_SPEED",
              "PILOT_SPEED_UP", "PILOT_SPEED_DN", "PILOT_ACCEL_Z", "XTRACK_ANG_LIM", "WP_YAW_BEHAVIOR",
              "FS_BATT_ENABLE", "FS_BATT_MAH", "FS_BATT_VOLTAGE", "FS_LEAK_ENABLE", "FS_PRESS_ENABLE",
              "FS_PRESS_MAX", "FS_TEMP_ENABLE", "FS_TEMP_MAX", "FS_EKF_ACTION", "FS_EKF_THRESH",
              "FS_CRASH_CHECK", "FS_TERRAIN_ENAB", "FORMAT_VERSION", "DISARM_DELAY", "ANGLE_MAX",
              "ORIGIN_LAT", "ORIGIN_LON", "ORIGIN_ALT", "SFC_NOBARO_THST", "LIGHTS_STEPS"]
    for n in range(7):
        names += [f"SR{n}_{k}" for k in ("RAW_SENS", "EXT_STAT", "RC_CHAN", "RAW_CTRL", "POSITION", "EXTRA1",
                                         "EXTRA2", "EXTRA3", "PARAMS", "ADSB")]
    for n in range(10):
        names += [f"SERIAL{n}_{k}" for k in ("PROTOCOL", "BAUD", "OPTIONS")]
    names += ["SERIAL_PASS1", "SERIAL_PASS2", "SERIAL_PASSTIMO"]
    for n in range(1, 9):
        names.append(f"MOT_{n}_DIRECTION")
    names += ["MOT_PWM_MIN", "MOT_PWM_MAX", "MOT_FV_CPLNG_K", "MOT_YAW_HEADROOM", "MOT_THST_EXPO", "MOT_SPIN_ARM",
              "MOT_SPIN_MIN", "MOT_SPIN_MAX", "MOT_BAT_VOLT_MAX", "MOT_BAT_VOLT_MIN", "MOT_BAT_CURR_MAX",
              "MOT_BAT_IDX", "MOT_PWM_TYPE", "MOT_SAFE_DISARM", "MOT_SAFE_TIME", "MOT_OPTIONS"]
    for suf in ("", "2", "3"):
        names += [f"INS_GYR{suf}OFFS_{a}" for a in "XYZ"] + [f"INS_ACC{suf}OFFS_{a}" for a in "XYZ"]
        names += [f"INS_ACC{suf}SCAL_{a}" for a in "XYZ"] + [f"INS_POS{suf or '1'}_{a}" for a in "XYZ"]
        names += [f"INS_GYR{suf}_ID", f"INS_ACC{suf}_ID", f"INS_USE{suf}", f"INS_GYR{suf}_CALTEMP",
                  f"INS_ACC{suf}_CALTEMP"]
    names += ["INS_GYRO_FILTER", "INS_ACCEL_FILTER", "INS_STILL_THRESH", "INS_GYR_CAL", "INS_TRIM_OPTION",
              "INS_ACC_BODYFIX", "INS_FAST_SAMPLE", "INS_ENABLE_MASK", "INS_GYRO_RATE", "INS_OPTIONS",
              "INS_RAW_LOG_OPT", "INS_TCAL_OPTIONS", "INS_LOG_BAT_CNT", "INS_LOG_BAT_MASK", "INS_LOG_BAT_OPT",
              "INS_LOG_BAT_LGIN", "INS_LOG_BAT_LGCT"]
    for h in ("HNTCH", "HNTC2"):
        names += [f"INS_{h}_{k}" for k in ("ENABLE", "MODE", "FREQ", "BW", "ATT", "REF", "OPTS", "HMNCS",
                                           "FM_RAT", "FREQ_MIN")]
    for suf in ("", "2", "3"):
        names += [f"COMPASS_OFS{suf}_{a}" for a in "XYZ"] + [f"COMPASS_DIA{suf}_{a}" for a in "XYZ"]
        names += [f"COMPASS_ODI{suf}_{a}" for a in "XYZ"] + [f"COMPASS_MOT{suf}_{a}" for a in "XYZ"]
        names += [f"COMPASS_DEV_ID{suf}", f"COMPASS_USE{suf}", f"COMPASS_ORIENT{suf}", f"COMPASS_SCALE{suf}",
                  f"COMPASS_EXTERN{suf or 'AL'}"]
    names += ["COMPASS_DEC", "COMPASS_LEARN", "COMPASS_AUTODEC", "COMPASS_MOTCT", "COMPASS_TYPEMASK",
              "COMPASS_FLTR_RNG", "COMPASS_AUTO_ROT", "COMPASS_OPTIONS", "COMPASS_ENABLE", "COMPASS_OFFS_MAX",
              "COMPASS_CAL_FIT", "COMPASS_PRIO1_ID", "COMPASS_PRIO2_ID", "COMPASS_PRIO3_ID", "COMPASS_DISBLMSK"]
    names += [f"AHRS_{k}" for k in ("GPS_GAIN", "GPS_USE", "YAW_P", "RP_P", "WIND_MAX", "TRIM_X", "TRIM_Y",
                                    "TRIM_Z", "ORIENTATION", "COMP_BETA", "GPS_MINSATS", "EKF_TYPE", "CUSTOM_ROLL",
                                    "CUSTOM_PIT", "CUSTOM_YAW", "OPTIONS")]
    for src in (1, 2, 3):
        names += [f"EK3_SRC{src}_{k}" for k in ("POSXY", "VELXY", "POSZ", "VELZ", "YAW")]
    names += [f"EK3_{k}" for k in (
        "ENABLE", "VELNE_M_NSE", "VELD_M_NSE", "VEL_I_GATE", "POSNE_M_NSE", "POS_I_GATE", "GLITCH_RAD",
        "ALT_M_NSE", "HGT_I_GATE", "HGT_DELAY", "MAG_M_NSE", "MAG_CAL", "MAG_I_GATE", "EAS_M_NSE", "EAS_I_GATE",
        "RNG_M_NSE", "RNG_I_GATE", "MAX_FLOW", "FLOW_M_NSE", "FLOW_I_GATE", "FLOW_DELAY", "GYRO_P_NSE",
        "ACC_P_NSE", "GBIAS_P_NSE", "ABIAS_P_NSE", "WIND_P_NSE", "WIND_PSCALE", "GPS_CHECK", "IMU_MASK",
        "CHECK_SCALE", "NOAID_M_NSE", "BETA_MASK", "YAW_M_NSE", "YAW_I_GATE", "TAU_OUTPUT", "MAGE_P_NSE",
        "MAGB_P_NSE", "RNG_USE_HGT", "TERR_GRAD", "BCN_M_NSE", "BCN_DELAY", "BCN_I_GTE", "RNG_USE_SPD",
        "ACC_BIAS_LIM", "MAG_MASK", "OGN_HGT_MASK", "VIS_VERR_MIN", "VIS_VERR_MAX", "WENC_VERR", "FLOW_USE",
        "HRT_FILT", "MAG_EF_LIM", "GSF_RUN_MASK", "GSF_USE_MASK", "GSF_RST_MAX", "ERR_THRESH", "AFFINITY",
        "DRAG_BCOEF_X", "DRAG_BCOEF_Y", "DRAG_M_NSE", "DRAG_MCOEF", "OGNM_TEST_SF", "GND_EFF_DZ", "PRIMARY",
        "LOG_LEVEL", "GPS_VACC_MAX", "OPTIONS", "SRC_OPTIONS")]
    for ax in ("RLL", "PIT", "YAW"):
        names += [f"ATC_RAT_{ax}_{k}" for k in ("P", "I", "D", "IMAX", "FLTT", "FLTE", "FLTD", "FF", "SMAX",
                                                 "PDMX", "D_FF", "NTF", "NEF")]
        names.append(f"ATC_ANG_{ax}_P")
    names += [f"ATC_{k}" for k in ("ACCEL_R_MAX", "ACCEL_P_MAX", "ACCEL_Y_MAX", "RATE_R_MAX", "RATE_P_MAX",
                                   "RATE_Y_MAX", "SLEW_YAW", "ANGLE_BOOST", "ANG_LIM_TC", "RATE_FF_ENAB",
                                   "INPUT_TC", "THR_MIX_MIN", "THR_MIX_MAX", "THR_MIX_MAN")]
    for ax in ("D", "NE"):
        names += [f"PSC_{ax}_POS_P", f"PSC_{ax}_VEL_P", f"PSC_{ax}_VEL_I", f"PSC_{ax}_VEL_D", f"PSC_{ax}_VEL_IMAX",
                  f"PSC_{ax}_VEL_FF", f"PSC_{ax}_VEL_FLTE", f"PSC_{ax}_VEL_FLTD", f"PSC_{ax}_ACC_P",
                  f"PSC_{ax}_ACC_I", f"PSC_{ax}_ACC_D", f"PSC_{ax}_ACC_IMAX", f"PSC_{ax}_ACC_FF",
                  f"PSC_{ax}_ACC_FLTT", f"PSC_{ax}_ACC_FLTE", f"PSC_{ax}_ACC_FLTD", f"PSC_{ax}_ACC_SMAX",
                  f"PSC_{ax}_JERK"]
    names += ["PSC_ANGLE_MAX", "PSC_TC_D", "PSC_TC_NE"]
    names += [f"WPNAV_{k}" for k in ("SPEED", "RADIUS", "SPEED_UP", "SPEED_DN", "ACCEL", "ACCEL_Z", "RFND_USE",
                                     "JERK", "TER_MARGIN", "ACCEL_C")]
    names += [f"LOIT_{k}" for k in ("SPEED", "ACC_MAX", "BRK_ACCEL", "BRK_JERK", "BRK_DELAY", "ANG_MAX",
                                    "OPTIONS")]
    names += ["CIRCLE_RADIUS", "CIRCLE_RATE", "CIRCLE_OPTIONS"]
    for b in ("BATT", "BATT2", "BATT3", "BATT4", "BATT5", "BATT6", "BATT7", "BATT8", "BATT9"):
        names += [f"{b}_{k}" for k in ("MONITOR", "CAPACITY", "SERIAL_NUM", "LOW_TIMER", "FS_VOLTSRC",
                                       "LOW_VOLT", "LOW_MAH", "CRT_VOLT", "CRT_MAH", "FS_LOW_ACT", "FS_CRT_ACT",
                                       "ARM_VOLT", "ARM_MAH", "OPTIONS", "VOLT_PIN", "CURR_PIN", "VOLT_MULT",
                                       "AMP_PERVLT", "AMP_OFFSET", "VLT_OFFSET")]
    names += ["BARO_PRIMARY", "BARO_EXT_BUS", "BARO_PROBE_EXT", "BARO_EXT_I2C_ADDR", "BARO_FLTR_RNG",
              "BARO_OPTIONS", "BARO_GND_TEMP", "BARO_ALT_OFFSET", "BARO_ALTERR_MAX", "BARO_THST_SCALE"]
    for n in (1, 2, 3):
        names += [f"BARO{n}_GND_PRESS", f"BARO{n}_DEVID"] + \
                 [f"BARO{n}_WCF_{k}" for k in ("ENABLE", "FWD", "BCK", "RGT", "LFT", "UP", "DN")]
    names += [f"GPS_{k}" for k in ("TYPE", "TYPE2", "NAVFILTER", "AUTO_SWITCH", "MIN_DGPS", "SBAS_MODE",
                                   "MIN_ELEV", "INJECT_TO", "SBP_LOGMASK", "RAW_DATA", "GNSS_MODE", "SAVE_CFG",
                                   "GNSS_MODE2", "AUTO_CONFIG", "RATE_MS", "RATE_MS2", "POS1_X", "POS1_Y",
                                   "POS1_Z", "POS2_X", "POS2_Y", "POS2_Z", "DELAY_MS", "DELAY_MS2", "BLEND_MASK",
                                   "BLEND_TC", "DRV_OPTIONS", "COM_PORT", "COM_PORT2", "PRIMARY", "CAN_NODEID1",
                                   "CAN_NODEID2", "MB1_TYPE", "MB2_TYPE", "HDOP_GOOD")]
    names += [f"MNT1_{k}" for k in ("TYPE", "DEFLT_MODE", "RC_RATE", "ROLL_MIN", "ROLL_MAX", "PITCH_MIN",
                                    "PITCH_MAX", "YAW_MIN", "YAW_MAX", "RETRACT_X", "RETRACT_Y", "RETRACT_Z",
                                    "NEUTRAL_X", "NEUTRAL_Y", "NEUTRAL_Z", "LEAD_RLL", "LEAD_PTCH", "SYSID_DFLT",
                                    "DEVID", "OPTIONS")]
    for n in (1, 2, 3):
        names += [f"LEAK{n}_PIN", f"LEAK{n}_LOGIC", f"LEAK{n}_TYPE"]
    names += [f"RNGFND1_{k}" for k in ("TYPE", "PIN", "SCALING", "OFFSET", "FUNCTION", "MIN_CM", "MAX_CM",
                                       "STOP_PIN", "RMETRIC", "PWRRNG", "GNDCLEAR", "ADDR", "POS_X", "POS_Y",
                                       "POS_Z", "ORIENT", "WSP_MAVG", "WSP_MEDF", "WSP_FRQ", "WSP_AVG", "WSP_THR",
                                       "WSP_BAUD", "RECV_ID", "SNR_MIN")]
    names += ["RNGFND_GAIN", "RNGFND_FILT", "RNGFND_SQ_MIN"]
    names += [f"SCHED_{k}" for k in ("DEBUG", "OPTIONS")]
    names += [f"LOG_{k}" for k in ("BITMASK", "BACKEND_TYPE", "DISARMED", "FILE_BUFSIZE", "REPLAY", "FILE_DSRMROT",
                                   "MAV_BUFSIZE", "FILE_TIMEOUT", "FILE_MB_FREE", "FILE_RATEMAX", "MAV_RATEMAX",
                                   "BLK_RATEMAX", "DARM_RATEMAX", "MAX_FILES")]
    names += [f"ARMING_{k}" for k in ("CHECK", "ACCTHRESH", "MIS_ITEMS", "OPTIONS", "MAGTHRESH", "CRSDP_IGN")]
    names += [f"BRD_{k}" for k in ("SER1_RTSCTS", "SER2_RTSCTS", "SAFETY_DEFLT", "SBUS_OUT", "SERIAL_NUM",
                                   "SAFETY_MASK", "HEAT_TARG", "TYPE", "IO_ENABLE", "SAFETYOPTION", "VBUS_MIN",
                                   "VSERVO_MIN", "SD_SLOWDOWN", "PWM_VOLT_SEL", "OPTIONS", "BOOT_DELAY",
                                   "HEAT_P", "HEAT_I", "HEAT_IMAX", "ALT_CONFIG", "HEAT_LOWMGN", "SD_MISSION",
                                   "SD_FENCE", "IO_DSHOT", "RADIO_TYPE")]
    names += [f"STAT_{k}" for k in ("BOOTCNT", "FLTTIME", "RUNTIME", "RESET")]
    names += [f"NTF_{k}" for k in ("LED_BRIGHT", "BUZZ_TYPES", "LED_OVERRIDE", "DISPLAY_TYPE", "OREO_THEME",
                                   "BUZZ_PIN", "LED_TYPES", "BUZZ_ON_LVL", "BUZZ_VOLUME", "LED_LEN")]
    names += [f"TERRAIN_{k}" for k in ("ENABLE", "SPACING", "OPTIONS", "MARGIN", "OFS_MAX")]
    names += [f"FENCE_{k}" for k in ("ENABLE", "TYPE", "ACTION", "ALT_MAX", "RADIUS", "MARGIN", "TOTAL",
                                     "ALT_MIN", "RET_RALLY", "RET_ALT", "AUTOENABLE", "OPTIONS")]
    names += [f"RALLY_{k}" for k in ("TOTAL", "LIMIT_KM", "INCL_HOME")]
    names += [f"SCR_{k}" for k in ("ENABLE", "VM_I_COUNT", "HEAP_SIZE", "DEBUG_OPTS", "USER1", "USER2", "USER3",
                                   "USER4", "USER5", "USER6", "DIR_DISABLE", "LD_CHECKSUM", "RUN_CHECKSUM",
                                   "THD_PRIORITY", "SDEV_EN", "SDEV1_PROTO", "SDEV2_PROTO", "SDEV3_PROTO")]
    for n in range(1, 7):
        names += [f"RELAY{n}_FUNCTION", f"RELAY{n}_PIN", f"RELAY{n}_DEFAULT", f"RELAY{n}_INVERTED"]
    names += [f"CAM1_{k}" for k in ("TYPE", "DURATION", "SERVO_ON", "SERVO_OFF", "TRIGG_DIST", "RELAY_ON",
                                    "INTRVAL_MIN", "FEEDBAK_PIN", "FEEDBAK_POL", "OPTIONS", "MNT_INST", "HFOV",
                                    "VFOV")]
    names += [f"GRIP_{k}" for k in ("ENABLE", "TYPE", "GRAB", "RELEASE", "NEUTRAL", "REGRAB", "CAN_ID",
                                    "AUTOCLOSE")]
    names += [f"AVOID_{k}" for k in ("ENABLE", "ANGLE_MAX", "DIST_MAX", "MARGIN", "BEHAVE", "BACKUP_SPD",
                                     "ALT_MIN", "ACCEL_MAX", "BACKUP_DZ")]
    names += [f"VISO_{k}" for k in ("TYPE", "POS_X", "POS_Y", "POS_Z", "ORIENT", "SCALE", "DELAY_MS",
                                    "VEL_M_NSE", "POS_M_NSE", "YAW_M_NSE", "QUAL_MIN")]
    names += [f"FFT_{k}" for k in ("ENABLE", "MINHZ", "MAXHZ", "SAMPLE_MODE", "WINDOW_SIZE", "WINDOW_OLAP",
                                   "FREQ_HOVER", "THR_REF", "SNR_REF", "ATT_REF", "BW_HOVER", "HMNC_FIT",
                                   "HMNC_PEAK", "NUM_FRAMES", "OPTIONS")]
    for n in (1, 2):
        names += [f"CAN_P{n}_DRIVER", f"CAN_P{n}_BITRATE", f"CAN_P{n}_FDBITRATE", f"CAN_D{n}_PROTOCOL",
                  f"CAN_D{n}_PROTOCOL2"]
    names += ["CAN_LOGLEVEL", "CAN_SLCAN_CPORT", "CAN_SLCAN_SERNUM", "CAN_SLCAN_TIMOUT", "CAN_SLCAN_SDELAY"]
    names += [f"EAHRS_{k}" for k in ("TYPE", "RATE", "OPTIONS", "SENSORS", "LOG_RATE")]
    names += [f"GEN_{k}" for k in ("TYPE", "OPTIONS")]
    names += [f"TEMP1_{k}" for k in ("TYPE", "BUS", "ADDR", "SRC", "SRC_ID", "PIN", "A0", "A1", "A2", "A3", "A4")]
    # SITL's own simulation parameters (ArduPilot's SIM_ group; present on SITL builds only)
    names += [f"SIM_{k}" for k in (
        "DRIFT_SPEED", "DRIFT_TIME", "ENGINE_MUL", "WIND_SPD", "WIND_DIR", "WIND_TURB", "WIND_T", "WIND_T_ALT",
        "WIND_T_COEF", "WIND_DIR_Z", "SERVO_SPEED", "SERVO_DELAY", "SERVO_FILTER", "SONAR_ROT", "SONAR_GLITCH",
        "SONAR_RND", "SONAR_SCALE", "SONAR_POS_X", "SONAR_POS_Y", "SONAR_POS_Z", "BATT_VOLTAGE", "BATT_CAP_AH",
        "RC_FAIL", "RC_CHANCOUNT", "FLOAT_EXCEPT", "ACC_RND", "ACC_FAIL_MSK", "ACC_LP_MULT", "ACC_TRIM_X",
        "ACC_TRIM_Y", "ACC_TRIM_Z", "ACC1_BIAS_X", "ACC1_BIAS_Y", "ACC1_BIAS_Z", "ACC2_BIAS_X", "ACC2_BIAS_Y",
        "ACC2_BIAS_Z", "ACC1_SCAL_X", "ACC1_SCAL_Y", "ACC1_SCAL_Z", "ACC2_SCAL_X", "ACC2_SCAL_Y", "ACC2_SCAL_Z",
        "ACC1_RND", "ACC2_RND", "GYR1_RND", "GYR2_RND", "GYR1_SCALE_X", "GYR1_SCALE_Y", "GYR1_SCALE_Z",
        "GYR2_SCALE_X", "GYR2_SCALE_Y", "GYR2_SCALE_Z", "GYR_FAIL_MSK", "GYR_FILE_RW", "ACCEL1_FAIL",
        "ACCEL2_FAIL", "BARO_RND", "BARO_DRIFT", "BARO_DISABLE", "BARO_GLITCH", "BARO_FREEZE", "BARO_DELAY",
        "BARO_WCF_FWD", "BARO_WCF_BAK", "BARO_WCF_RGT", "BARO_WCF_LFT", "BARO_WCF_UP", "BARO_WCF_DN",
        "BARO_COUNT", "BAR2_RND", "BAR2_DRIFT", "BAR2_DISABLE", "BAR2_GLITCH", "BAR2_FREEZE", "BAR2_DELAY",
        "MAG_RND", "MAG_ERROR", "MAG_DELAY", "MAG1_OFS_X", "MAG1_OFS_Y", "MAG1_OFS_Z", "MAG1_DIA_X",
        "MAG1_DIA_Y", "MAG1_DIA_Z", "MAG1_ODI_X", "MAG1_ODI_Y", "MAG1_ODI_Z", "MAG1_ORIENT", "MAG1_SCALING",
        "MAG1_DEVID", "MAG1_FAIL", "MAG2_OFS_X", "MAG2_OFS_Y", "MAG2_OFS_Z", "MAG2_ORIENT", "MAG2_DEVID",
        "MAG2_FAIL", "MAG_ALY_X", "MAG_ALY_Y", "MAG_ALY_Z", "MAG_ALY_HGT", "MAG_MOT_X", "MAG_MOT_Y",
        "MAG_MOT_Z", "GPS1_ENABLE", "GPS1_TYPE", "GPS1_BYTELOSS", "GPS1_NUMSATS", "GPS1_GLITCH_X",
        "GPS1_GLITCH_Y", "GPS1_GLITCH_Z", "GPS1_HZ", "GPS1_DRIFTALT", "GPS1_POS_X", "GPS1_POS_Y", "GPS1_POS_Z",
        "GPS1_DELAY_MS", "GPS1_NOISE", "GPS1_LCKTIME", "GPS1_ALT_OFS", "GPS1_HDG", "GPS1_ACC", "GPS1_VERR_X",
        "GPS1_VERR_Y", "GPS1_VERR_Z", "GPS1_JAM", "TERRAIN", "FLOW_ENABLE", "FLOW_RATE", "FLOW_DELAY",
        "FLOW_POS_X", "FLOW_POS_Y", "FLOW_POS_Z", "ADSB_COUNT", "ADSB_RADIUS", "ADSB_ALT", "ADSB_TX",
        "PIN_MASK", "SPEEDUP", "IMU_POS_X", "IMU_POS_Y", "IMU_POS_Z", "IMU_COUNT", "IMU_ORIENT", "IMUT_START",
        "IMUT_END", "IMUT_TCONST", "IMUT_FIXED", "LED_LAYOUT", "OPOS_LAT", "OPOS_LNG", "OPOS_ALT", "OPOS_HDG",
        "WOW_PIN", "RATE_HZ", "LOOP_DELAY", "WAVE_ENABLE", "WAVE_LENGTH", "WAVE_AMP", "WAVE_DIR", "WAVE_SPEED",
        "SHIP_ENABLE", "SHIP_SPEED", "SHIP_PSIZE", "SHIP_SYSID", "SHIP_DSIZE", "GND_BEHAV", "TEMP_START",
        "TEMP_BRD_OFF", "TEMP_TCONST", "TEMP_BFACTOR", "VIB_FREQ_X", "VIB_FREQ_Y", "VIB_FREQ_Z", "VIB_MOT_MAX",
        "VIB_MOT_MULT", "INS_THR_MIN", "MAG3_DEVID", "OH_MASK", "OH_RELAY_MSK", "ESC_TELEM", "ESC_ARM_RPM",
        "SAFETY_STATE", "TIME_JITTER", "UART_LOSS", "BZ_ENABLE", "BZ_PIN", "GRPS_ENABLE", "GRPS_PIN",
        "GRPS_RELEASE", "GRPS_GRAB", "GRPS_REVERSE", "GRPE_ENABLE", "GRPE_PIN", "PARA_ENABLE", "PARA_PIN",
        "SPR_ENABLE", "SPR_PUMP", "SPR_SPIN", "EFI_TYPE", "FTOWESC_ENA", "FTOWESC_POW", "IE24_ENABLE",
        "IE24_STATE", "IE24_ERROR", "VICON_FAIL", "VICON_GLIT_X", "VICON_GLIT_Y", "VICON_GLIT_Z",
        "VICON_POS_X", "VICON_POS_Y", "VICON_POS_Z", "VICON_TMASK", "VICON_VGLI_X", "VICON_VGLI_Y",
        "VICON_VGLI_Z", "VICON_YAW", "VICON_YAWERR", "RATE_DRIFT", "RFND_FAIL")]
    return names


class ParamTable:
    """The board's parameters: name -> (value, MAV_PARAM_TYPE), in a fixed order (the index a
    list PARAM_VALUE reports): the modelled parameters first, then the unmodelled names, to
    ``count`` in all.  ``overrides`` replace defaults at construction (unknown names: KeyError)."""

    def __init__(self, overrides: dict[str, float] | None = None, *, fs_gcs_timeout: bool = False,
                 count: int = ARDUSUB_PARAM_COUNT):
        self._p = default_params(fs_gcs_timeout=fs_gcs_timeout)
        for k, v in (overrides or {}).items():
            if k not in self._p:
                raise KeyError(f"simulated board: unknown parameter {k!r}")
            self._p[k] = (float(v), self._p[k][1])
        self.modelled = list(self._p)
        for name in _unmodelled_names():
            if len(self._p) >= count:
                break
            if name not in self._p:
                self._p[name] = (0.0, _R32)
        self.names = list(self._p)
        self._index = {n: i for i, n in enumerate(self.names)}
        self.version = 0                  # bumped on every change (the board caches what it derives)

    def __contains__(self, name) -> bool:
        return name in self._p

    def __len__(self) -> int:
        return len(self.names)

    def value(self, name: str) -> float:
        return self._p[name][0]

    def index(self, name: str) -> int:
        return self._index[name]

    def set(self, name: str, value: float) -> None:
        """Set a known parameter as the board stores it (float32)."""
        self._p[name] = (_float32(value), self._p[name][1])
        self.version += 1

    def set_from_gcs(self, name: str, value: float) -> bool:
        """PARAM_SET: False (and nothing changes, no reply) for an unknown name or a non-finite
        value; an integer parameter takes the value truncated toward zero (51.7 -> 51)."""
        if name not in self._p:
            return False                 # ArduPilot ignores unknown names (no reply)
        val = float(value)
        if not math.isfinite(val):
            return False
        ptype = self._p[name][1]
        if ptype != _R32:
            val = float(math.trunc(val))
        self._p[name] = (_float32(val), ptype)
        self.version += 1
        return True

    def value_message(self, mav, name: str, index: int = NO_INDEX):
        """The PARAM_VALUE that reports ``name``: its value, type, the full count, and
        ``index`` (65535 for a reply to a read by name or a set)."""
        val, ptype = self._p[name]
        return mav.param_value_encode(name.encode(), val, ptype, len(self.names), index)


def _float32(x: float) -> float:
    return float(np.float32(x))
