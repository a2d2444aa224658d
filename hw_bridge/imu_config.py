"""The IMU input's config (`[can.imu]` of a hardware run config, or `[imu]` of a file for `locokit imu-driver`
alone) and the source registry.

```toml
[can.imu]
source = "mip_serial"          # "bus": ImuSample on locokit/<robot_id>/imu; "mip_serial": a MIP device
port = "/dev/ttyACM0"          # a device path or a pyserial URL (mip_serial)
baud = 115200
rate_hz = 200.0                # what the device is set to stream (the emulator and the driver use it)
stale_timeout_s = 0.05         # a reading older than this is stale
base_from_sensor = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]   # v_base = R v_sensor (mip_serial)
```

docs/imu.md describes every key.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np

from bus.errors import ConfigError
from bus.records import Shape, build, require
from hw_bridge.imu_mip import FLIP_YZ, check_rotation

# Source name -> "module:Class"; the module is imported only when its source is configured.
# Each class has `from_config(cfg, transport, robot_id, clock)` and the ImuSource methods.
IMU_SOURCES: Mapping[str, str] = {
    "bus": "hw_bridge.imu_bus:BusImu",
    "mip_serial": "hw_bridge.imu_mip:SerialImu",
}


@dataclass(frozen=True, slots=True)
class ImuConfig:
    source: Literal["bus", "mip_serial"]
    port: str = ""
    baud: int = 115200
    rate_hz: float = 200.0
    stale_timeout_s: float = 0.05
    base_from_sensor: Annotated[np.ndarray, Shape(3, 3)] = field(default_factory=FLIP_YZ.copy)

    def __post_init__(self) -> None:
        require(self.source != "mip_serial" or bool(self.port), "port",
                "a serial device or pyserial URL for source 'mip_serial'", self.port)
        require(0 < self.baud <= 12_000_000, "baud", "a baud rate in 1..12000000", self.baud)
        require(0 < self.rate_hz <= 10_000, "rate_hz", "a rate in (0, 10000] Hz", self.rate_hz)
        require(1.0 / self.rate_hz < self.stale_timeout_s <= 1.0, "stale_timeout_s",
                f"longer than one sample period ({1.0 / self.rate_hz:g} s) and at most 1 s", self.stale_timeout_s)
        object.__setattr__(self, "base_from_sensor", check_rotation(self.base_from_sensor, "base_from_sensor"))


def load_imu_config(table: Any, where: str) -> ImuConfig:
    """Build an ImuConfig from a TOML table; ConfigError names `where`, the key, what was expected and got."""
    return build(ImuConfig, table, where)


def imu_table(doc: Mapping[str, Any], where: str) -> str:
    """Which table of a run config holds the IMU: "imu" or "can.imu" (ConfigError if both or neither)."""
    can = doc.get("can")
    nested = isinstance(can, Mapping) and "imu" in can
    if nested and "imu" in doc:
        raise ConfigError(f"{where}: expected one IMU table, got both [imu] and [can.imu]")
    if nested:
        return "can.imu"
    if "imu" in doc:
        return "imu"
    raise ConfigError(f"{where}: missing required section [can.imu] (or, in a file for the imu-driver alone, [imu])")


def imu_config_from(doc: Mapping[str, Any], where: str) -> ImuConfig:
    """The `[can.imu]` or `[imu]` table of a run config (exactly one of them)."""
    table = imu_table(doc, where)
    data = doc["can"]["imu"] if table == "can.imu" else doc["imu"]
    return load_imu_config(data, f"{where} [{table}]")


def resolve_imu_source(source: str) -> type:
    if source not in IMU_SOURCES:
        raise ConfigError(f"imu.source: expected one of {sorted(IMU_SOURCES)}, got {source!r}")
    module, _, attr = IMU_SOURCES[source].partition(":")
    return getattr(importlib.import_module(module), attr)


def make_imu_source(cfg: ImuConfig, transport: Any, robot_id: str, *,
                    clock: Callable[[], float] = time.monotonic) -> Any:
    """The configured ImuSource, started: `latest()` answers from now on; `close()` it when done.

    `transport` is needed by source "bus" only (it subscribes to locokit/<robot_id>/imu).
    """
    return resolve_imu_source(cfg.source).from_config(cfg, transport, robot_id, clock)
