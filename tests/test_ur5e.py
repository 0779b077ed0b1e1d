"""The real-robot driver: the RG2 client against a real Modbus TCP server holding the Compute Box's
registers, the UR5e's command translation through the driver interface, and a hardware test that
runs only when HGCR_UR_HOST names a robot."""

from __future__ import annotations

import asyncio
import os
import threading
import time

import numpy as np
import pytest
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator.simdata import DataType, SimData
from pymodbus.simulator.simdevice import SimDevice

from common.bus.router import free_tcp_endpoint
from common.robot.motion import grasp_place
from common.robot.rg2 import DEVICE, REG_ACTUAL_WIDTH, REG_CONTROL, REG_WIDTH, RG2
from common.robot.ur5e import UR5eDriver


class ComputeBox:
    """The RG2's registers on a real Modbus TCP server: a grip command moves the fingers to the target
    width, or onto an object ``object_width`` (1/10 mm) thick between them (then: grip detected)."""

    def __init__(self) -> None:
        self.object_width = 0
        self.registers: list[int] | None = None

    async def action(self, function_code, start_address, address, count, current_registers, set_values):
        self.registers = current_registers
        if set_values and address <= REG_CONTROL < address + len(set_values):
            values = dict(zip(range(address, address + len(set_values)), set_values))
            target = values.get(REG_WIDTH, current_registers[REG_WIDTH - start_address])
            if values[REG_CONTROL] == 1:
                i = REG_ACTUAL_WIDTH - start_address
                current_registers[i] = max(target, self.object_width)
                current_registers[i + 1] = 2 if self.object_width > target else 0
        return None

    def values(self, address: int, count: int) -> list[int]:
        assert self.registers is not None, "no Modbus request came yet"
        return list(self.registers[address:address + count])


@pytest.fixture
def compute_box():
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    box = ComputeBox()
    registers = [0] * 300
    registers[REG_ACTUAL_WIDTH] = 1100  # open, idle
    device = SimDevice(id=DEVICE, simdata=[SimData(0, count=300, values=registers, datatype=DataType.REGISTERS)],
                       action=box.action)
    loop = asyncio.new_event_loop()
    holder = {}

    async def serve() -> None:
        holder["server"] = ModbusTcpServer(device, address=("127.0.0.1", port))
        await holder["server"].serve_forever()

    thread = threading.Thread(target=lambda: loop.run_until_complete(serve()), daemon=True)
    thread.start()
    time.sleep(0.5)
    yield port, box
    asyncio.run_coroutine_threadsafe(holder["server"].shutdown(), loop).result(5)
    thread.join(5)


def test_rg2_grips_reports_width_and_refuses_out_of_range(compute_box):
    port, block = compute_box
    rg2 = RG2("127.0.0.1", port)
    try:
        assert rg2.status().width_m == pytest.approx(0.11)
        assert rg2.grip() is False and rg2.status().width_m == 0.0  # nothing between the fingers
        block.object_width = 20  # 2 mm of cloth
        assert rg2.grip(15.0) is True and rg2.status().width_m == pytest.approx(0.002)
        assert block.values(0, 3) == [150, 0, 1]  # 15 N, width 0, grip
        rg2.open(0.04)
        assert rg2.status().width_m == pytest.approx(0.04)
        with pytest.raises(ValueError, match="width"):
            rg2.move(0.2)
    finally:
        rg2.close()
    with pytest.raises(ConnectionError, match="Compute Box"):
        RG2("127.0.0.1", int(free_tcp_endpoint().rsplit(":", 1)[1]), timeout=0.5)


class RecordingRTDE:
    """Stands in for a robot (none is reachable here): records the RTDE calls the driver makes."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.pose = [-0.5, 0.0, 0.3, np.pi, 0.0, 0.0]
        self.protective = False

    def moveL(self, *args):
        self.calls.append(("moveL",) + args)
        last = args[0][-1] if isinstance(args[0][0], list) else args[0]
        self.pose = list(last[:6])
        return True

    def stopL(self, *args):
        self.calls.append(("stopL",) + args)

    def getActualTCPPose(self):
        return self.pose

    def getActualQ(self):
        return [0.0] * 6

    def isProtectiveStopped(self):
        return self.protective


def test_ur5e_driver_translates_the_motion_into_rtde_calls(compute_box):
    port, block = compute_box
    block.object_width = 20
    rtde = RecordingRTDE()
    driver = UR5eDriver("robot", gripper=RG2("127.0.0.1", port), control=rtde, receive=rtde)
    result = grasp_place(driver, np.array([-0.6, -0.1, 0.004]), np.array([-0.4, 0.1, 0.0]))
    assert result.ok, result
    moves = [c for c in rtde.calls if c[0] == "moveL"]
    assert moves[0][1] == pytest.approx([-0.6, -0.1, 0.054, np.pi, 0.0, 0.0]) and moves[0][2:4] == (0.2, 0.5)
    path = next(c[1] for c in moves if isinstance(c[1][0], list))  # the carry: one blended path
    assert len(path) == 24 and all(len(row) == 9 and row[8] > 0 for row in path)
    assert path[-1][:3] == pytest.approx([-0.4, 0.1, 0.022])
    rtde.protective = True
    stopped = grasp_place(driver, np.array([-0.6, -0.1, 0.004]), np.array([-0.4, 0.1, 0.0]))
    assert not stopped.ok and "protective stop" in stopped.error and "teach pendant" in stopped.error
    driver.stopL()
    assert rtde.calls[-1][0] == "stopL"
    driver.gripper.close()


@pytest.mark.skipif(not os.environ.get("HGCR_UR_HOST"), reason="HGCR_UR_HOST is not set: no UR5e to talk to")
def test_ur5e_hardware_reads_its_state_and_moves_a_centimetre_up():
    driver = UR5eDriver(os.environ["HGCR_UR_HOST"], gripper_host=os.environ.get("HGCR_RG2_HOST"))
    try:
        pose = driver.getActualTCPPose()
        assert len(pose) == 6 and len(driver.getActualQ()) == 6 and not driver.isProtectiveStopped()
        up = list(pose)
        up[2] += 0.01
        assert driver.moveL(up, 0.05, 0.2)
        assert abs(driver.getActualTCPPose()[2] - up[2]) < 0.002
        assert driver.moveL(pose, 0.05, 0.2)
    finally:
        driver.close()
