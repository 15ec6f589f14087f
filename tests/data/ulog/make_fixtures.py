"""Writes the ULog fixtures of tests/sitl/test_ulog_flight.py from the real sample log.

The tests import its helpers (``make_data``, ``make_format``, ``replace_topics``) to build their
own variants, and check that the fixtures here are what it writes.

Run from the repository root: ``.venv/bin/python tests/data/ulog/make_fixtures.py [LOG]``
(LOG defaults to /work/shared/data/px4-ulog/cubeorange-v1.11.2.ulg). Each fixture is the
loaded log with its data edited and written back with pyulog's ``ULog.write_ulog``; README.md
says what each one is.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pyulog import ULog  # type: ignore[import-untyped]

HERE = Path(__file__).resolve().parent
SAMPLE_LOG = Path("/work/shared/data/px4-ulog/cubeorange-v1.11.2.ulg")

# The cut: the start of the flight, with the position topic's real 161 ms pause after its
# first sample, the vehicle_status samples, and "Takeoff detected" at 22.68 s.
CUT_START_US = 20_200_000
CUT_END_US = 23_200_000
KEPT_TOPICS = (
    "vehicle_local_position",
    "vehicle_attitude",
    "vehicle_angular_velocity",
    "vehicle_status",
)
INFO_KEYS = (
    "ver_sw",
    "ver_sw_release",
    "ver_sw_branch",
    "ver_hw",
    "sys_name",
    "sys_mcu",
    "time_ref_utc",
)


def make_data(
    name: str, msg_id: int, fields: Sequence[tuple[str, str]], columns: dict[str, Any]
) -> Any:
    """A ULog.Data of flat (type, name) fields, e.g. ("float", "q[0]")."""
    data = object.__new__(ULog.Data)
    data.multi_id, data.msg_id, data.name, data.timestamp_idx = 0, msg_id, name, 0
    data.field_data = [ULog._FieldData(field, kind) for kind, field in fields]
    dtypes = {"uint64_t": np.uint64, "float": np.float32, "uint8_t": np.uint8, "int8_t": np.int8}
    data.data = {field: np.asarray(columns[field], dtypes[kind]) for kind, field in fields}
    return data


def flat_fields(declaration: str) -> list[tuple[str, str]]:
    """ULog format fields as flat (type, name) pairs: "float[2] q; uint8_t c" → q[0], q[1], c."""
    fields = []
    for item in filter(None, (part.strip() for part in declaration.split(";"))):
        kind, name = item.split()
        base, _, size = kind.partition("[")
        if size:
            fields += [(base, f"{name}[{i}]") for i in range(int(size.rstrip("]")))]
        else:
            fields.append((kind, name))
    return fields


def make_format(name: str, fields: Sequence[tuple[str, str]]) -> Any:
    """A ULog.MessageFormat from flat fields, arrays folded back (q[0]…q[3] → float[4] q)."""
    folded: list[tuple[str, int, str]] = []
    for kind, field in fields:
        base, _, index = field.partition("[")
        if index and folded and folded[-1][2] == base:
            folded[-1] = (kind, folded[-1][1] + 1, base)
        else:
            folded.append((kind, 1 if index else 0, base))
    message_format = object.__new__(ULog.MessageFormat)
    message_format.name, message_format.fields = name, folded
    return message_format


def hold(sample_time: np.ndarray, time: np.ndarray) -> np.ndarray:
    return np.searchsorted(sample_time, time, side="right") - 1


def cut(log: Path) -> Any:
    ulog = ULog(str(log))
    # The dropout: pyulog stamps it 1194 s (its running maximum, pushed there by the 'mission'
    # topic's stamp); in the file it follows the data of the start of logging, 20.309 s.
    dropout = ulog.dropouts[0]
    dropout.timestamp = ulog.start_timestamp
    kept = []
    for data in ulog.data_list:
        if data.name in KEPT_TOPICS and data.multi_id == 0:
            t = data.data["timestamp"]
            inside = (t >= CUT_START_US) & (t < CUT_END_US)
            data.data = {k: v[inside] for k, v in data.data.items()}
            kept.append(data)
    ulog._data_list = kept
    ulog._message_formats = {n: f for n, f in ulog.message_formats.items() if n in KEPT_TOPICS}
    ulog._msg_info_dict = {k: ulog.msg_info_dict[k] for k in INFO_KEYS}
    ulog._msg_info_multiple_dict = {}
    ulog._initial_parameters, ulog._changed_parameters, ulog._default_parameters = {}, [], {}
    ulog._logged_messages = [
        m for m in ulog.logged_messages if CUT_START_US <= m.timestamp < CUT_END_US
    ]
    ulog._logged_messages_tagged = {}
    ulog._dropouts = [dropout]
    return ulog


def topic(ulog: Any, name: str) -> Any:
    return next(d for d in ulog.data_list if d.name == name)


def replace_topics(ulog: Any, drop: Sequence[str], add: Sequence[tuple[Any, Any]]) -> None:
    ulog._data_list = [d for d in ulog.data_list if d.name not in drop] + [d for d, _ in add]
    for name in drop:
        ulog._message_formats.pop(name, None)
    for data, message_format in add:
        ulog._message_formats[data.name] = message_format


def rates_in_attitude(log: Path) -> Any:
    """(a) PX4 ≤ 1.9: body rates in vehicle_attitude, no vehicle_angular_velocity."""
    ulog = cut(log)
    attitude, angular = topic(ulog, "vehicle_attitude"), topic(ulog, "vehicle_angular_velocity")
    keep = hold(angular.data["timestamp"], attitude.data["timestamp"]) >= 0
    t = attitude.data["timestamp"][keep]
    rates = {
        name: angular.data[f"xyz[{i}]"][hold(angular.data["timestamp"], t)]
        for i, name in enumerate(("rollspeed", "pitchspeed", "yawspeed"))
    }
    fields = flat_fields(
        "uint64_t timestamp; float rollspeed; float pitchspeed; float yawspeed; float[4] q; "
        "float[4] delta_q_reset; uint8_t quat_reset_counter"
    )
    columns = {k: v[keep] for k, v in attitude.data.items()} | rates
    new = make_data("vehicle_attitude", attitude.msg_id, fields, columns)
    replace_topics(
        ulog,
        ["vehicle_attitude", "vehicle_angular_velocity"],
        [(new, make_format("vehicle_attitude", fields))],
    )
    return ulog


def odometry_only(log: Path) -> Any:
    """(b) PX4 ≥ 1.14: vehicle_odometry only, velocity in body FRD (velocity_frame 3)."""
    ulog = cut(log)
    local = topic(ulog, "vehicle_local_position")
    attitude, angular = topic(ulog, "vehicle_attitude"), topic(ulog, "vehicle_angular_velocity")
    t_local = local.data["timestamp"]
    i_att = hold(attitude.data["timestamp"], t_local)
    i_rates = hold(angular.data["timestamp"], t_local)
    keep = (i_att >= 0) & (i_rates >= 0)
    t, i_att, i_rates = t_local[keep], i_att[keep], i_rates[keep]
    q = np.column_stack([attitude.data[f"q[{i}]"][i_att] for i in range(4)]).astype(np.float64)
    unit = q / np.linalg.norm(q, axis=1, keepdims=True)
    v_ned = np.column_stack([local.data[k][keep] for k in ("vx", "vy", "vz")]).astype(np.float64)
    # v_frd = Rᵀ(q) v_ned: the conjugate quaternion's rotation.
    w, u = unit[:, :1], -unit[:, 1:]
    s = 2.0 * np.cross(u, v_ned)
    v_frd = v_ned + w * s + np.cross(u, s)
    counter_fields = ("xy", "z", "vxy", "vz", "heading")
    counters = attitude.data["quat_reset_counter"][i_att].astype(np.uint32)
    for name in counter_fields:
        counters += local.data[f"{name}_reset_counter"][keep]
    columns: dict[str, Any] = {"timestamp": t, "timestamp_sample": t}
    for i, axis in enumerate("xyz"):
        columns[f"position[{i}]"] = local.data[axis][keep]
        columns[f"velocity[{i}]"] = v_frd[:, i]
        columns[f"angular_velocity[{i}]"] = angular.data[f"xyz[{i}]"][i_rates]
        for name in ("position_variance", "orientation_variance", "velocity_variance"):
            columns[f"{name}[{i}]"] = np.zeros(t.shape[0])
    for i in range(4):
        columns[f"q[{i}]"] = attitude.data[f"q[{i}]"][i_att]
    columns["pose_frame"] = np.full(t.shape[0], 1)  # NED
    columns["velocity_frame"] = np.full(t.shape[0], 3)  # BODY_FRD
    columns["reset_counter"] = counters % 256
    columns["quality"] = np.zeros(t.shape[0])
    # PX4 ≥ 1.14 msg/VehicleOdometry.msg, in the logger's order (largest fields first).
    fields = flat_fields(
        "uint64_t timestamp; uint64_t timestamp_sample; float[3] position; float[4] q; "
        "float[3] velocity; float[3] angular_velocity; float[3] position_variance; "
        "float[3] orientation_variance; float[3] velocity_variance; uint8_t pose_frame; "
        "uint8_t velocity_frame; uint8_t reset_counter; int8_t quality"
    )
    msg_id = max(d.msg_id for d in ulog.data_list) + 1
    odometry = make_data("vehicle_odometry", msg_id, fields, columns)
    replace_topics(
        ulog,
        ["vehicle_local_position", "vehicle_attitude", "vehicle_angular_velocity"],
        [(odometry, make_format("vehicle_odometry", fields))],
    )
    return ulog


def no_attitude(log: Path) -> Any:
    """(c) vehicle_local_position and vehicle_status only, the first 0.5 s of the cut."""
    ulog = cut(log)
    replace_topics(ulog, ["vehicle_attitude", "vehicle_angular_velocity"], [])
    for data in ulog.data_list:
        early = data.data["timestamp"] < CUT_START_US + 500_000
        data.data = {k: v[early] for k, v in data.data.items()}
    ulog._logged_messages = []
    return ulog


FIXTURES = {
    "cubeorange-v1.11.2-cut.ulg": cut,
    "rates-in-attitude.ulg": rates_in_attitude,
    "odometry-v1.14-body-velocity.ulg": odometry_only,
    "no-attitude.ulg": no_attitude,
}


def write_all(log: Path, out_dir: Path) -> list[Path]:
    """Every fixture, from ``log``, into ``out_dir``."""
    paths = []
    for name, make in FIXTURES.items():
        path = out_dir / name
        make(log).write_ulog(str(path))
        paths.append(path)
    return paths


def main(argv: Sequence[str]) -> None:
    log = Path(argv[1]) if len(argv) > 1 else SAMPLE_LOG
    for path in write_all(log, HERE):
        print(f"{path.name}: {path.stat().st_size / 1024:.0f} KiB")


if __name__ == "__main__":
    main(sys.argv)
