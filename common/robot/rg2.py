"""The OnRobot RG2 gripper over Modbus TCP, through the OnRobot Compute Box (`pymodbus`).

Register map of the Compute Box for RG2/RG6 (device address 65): holding registers 0 target force
(1/10 N, 0–400 on an RG2), 1 target width (1/10 mm, 0–1100), 2 control (1: grip, 8: stop, 16: grip
with the fingertip offset); input side 258 fingertip offset, 263 depth, 267 actual width (1/10 mm),
268 status (bit 0 busy, bit 1 grip detected, bits 2–5 safety switches, bit 6 safety error).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

DEVICE = 65
REG_FORCE, REG_WIDTH, REG_CONTROL = 0, 1, 2
REG_ACTUAL_WIDTH, REG_STATUS = 267, 268
CTRL_GRIP, CTRL_STOP, CTRL_GRIP_OFFSET = 1, 8, 16
MAX_WIDTH_M, MAX_FORCE_N = 0.110, 40.0


class GripperError(RuntimeError):
    """The gripper cannot be reached or reports a safety error; the text says which and what to do."""


@dataclass
class RG2Status:
    busy: bool
    grip_detected: bool
    safety_error: bool
    width_m: float


class RG2:
    def __init__(self, host: str, port: int = 502, device: int = DEVICE, timeout: float = 2.0) -> None:
        self.host, self.port, self.device = host, port, device
        self.client = ModbusTcpClient(host, port=port, timeout=timeout)
        if not self.client.connect():
            raise ConnectionError(f"cannot reach the OnRobot Compute Box at {host}:{port} (Modbus TCP): is it "
                               "powered, on this network, and is Modbus TCP enabled in its web client?")

    def _read(self, address: int, count: int = 1) -> list[int]:
        try:
            r = self.client.read_holding_registers(address, count=count, device_id=self.device)
        except ModbusException as e:
            raise GripperError(f"RG2 read of register {address} failed: {e}") from None
        if r.isError():
            raise GripperError(f"RG2 read of register {address} failed: {r}")
        return list(r.registers)

    def _write(self, address: int, values: list[int]) -> None:
        try:
            r = self.client.write_registers(address, values, device_id=self.device)
        except ModbusException as e:
            raise GripperError(f"RG2 write of register {address} failed: {e}") from None
        if r.isError():
            raise GripperError(f"RG2 write of register {address} failed: {r}")

    def status(self) -> RG2Status:
        width, status = self._read(REG_ACTUAL_WIDTH, 2)
        return RG2Status(busy=bool(status & 1), grip_detected=bool(status & 2), safety_error=bool(status & 64),
                         width_m=width / 10000.0)

    def move(self, width_m: float, force_n: float = 20.0, wait_s: float = 3.0) -> RG2Status:
        """Drive the fingers to ``width_m`` with at most ``force_n``; wait until the gripper is idle."""
        if not 0.0 <= width_m <= MAX_WIDTH_M or not 0.0 <= force_n <= MAX_FORCE_N:
            raise ValueError(f"RG2 width must be 0–{MAX_WIDTH_M} m and force 0–{MAX_FORCE_N} N, "
                             f"got {width_m} m, {force_n} N")
        self._write(REG_FORCE, [round(force_n * 10), round(width_m * 10000), CTRL_GRIP])
        deadline = time.monotonic() + wait_s
        while True:
            st = self.status()
            if st.safety_error:
                raise GripperError("RG2 safety error (a finger safety switch): release it and power-cycle the "
                                   "tool from the Compute Box")
            if not st.busy or time.monotonic() > deadline:
                return st
            time.sleep(0.02)

    def grip(self, force_n: float = 20.0) -> bool:
        """Close on whatever is between the fingers; True if the gripper detected a grip."""
        return self.move(0.0, force_n).grip_detected

    def open(self, width_m: float = 0.04) -> None:
        self.move(width_m)

    def stop(self) -> None:
        self._write(REG_CONTROL, [CTRL_STOP])

    def close(self) -> None:
        self.client.close()
