"""`hgcr secure init`: certificates, passwords and the router configuration of a real cell."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from common.bus.security import SERVICE_USERS, cell_env, make_cell


def init(folder: Path, hosts: list[str], port: int) -> dict[str, Any]:
    if folder.exists() and any(folder.iterdir()):
        raise ValueError(f"{folder} is not empty: a cell's keys are never overwritten (choose a new folder)")
    cell = make_cell(folder, hosts=hosts, port=port)
    return {
        "folder": str(folder), "router_config": str(cell.router_config), "ca": str(cell.ca),
        "router": f"hgcr router --config {cell.router_config}",
        "env": {user: cell_env(folder, user) for user in SERVICE_USERS},
    }
