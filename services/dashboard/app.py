"""The live page's web app: the page, ``/api/snapshot``, and a websocket that pushes snapshots."""

from __future__ import annotations

import asyncio
from pathlib import Path

from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from common.web import add_shared_assets
from services.dashboard.view import RunView

STATIC = Path(__file__).parent / "static"


def create_app(view: RunView, refresh_s: float = 1.0, foxglove_port: int | None = None) -> FastAPI:
    app = FastAPI(title="hgcr dashboard", docs_url=None, redoc_url=None)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    add_shared_assets(app)

    async def snapshot() -> dict:
        snap = await run_in_threadpool(view.snapshot)
        snap["foxglove_port"] = foxglove_port
        return snap

    @app.get("/")
    def index() -> FileResponse:
        return FileResponse(STATIC / "dashboard.html")

    @app.get("/api/snapshot")
    async def api_snapshot() -> dict:
        return await snapshot()

    @app.websocket("/ws")
    async def socket(ws: WebSocket) -> None:
        await ws.accept()
        try:
            while True:
                await ws.send_json(await snapshot())
                await asyncio.sleep(refresh_s)
        except (WebSocketDisconnect, RuntimeError):
            pass

    return app
