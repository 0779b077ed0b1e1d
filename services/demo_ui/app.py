"""The demo page's web app: the page, its assets, and one websocket per open page.

Messages from the page (JSON): ``{"op": "check", "grasp": [u, v]}`` (the first click: answered
``{"op": "checked", "p_g": i}`` or an error, so a bad grasp is refused before the placement is
clicked), ``{"op": "act", "grasp": [u, v], "place": [u, v]}``, ``{"op": "keep"}``, ``{"op": "discard"}``.
Every open page receives ``{"op": "view", ...}`` after each change; a message the server cannot use is
answered ``{"op": "error", "message": ...}`` and changes nothing.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from fastapi import FastAPI, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool

from common.tasks.workspace import ClickError
from common.web import add_shared_assets
from services.demo_ui.session import DemoSession

log = logging.getLogger(__name__)
STATIC = Path(__file__).parent / "static"


def create_app(session: DemoSession) -> FastAPI:
    app = FastAPI(title="hgcr demo-ui", docs_url=None, redoc_url=None)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    add_shared_assets(app)
    pages: set[WebSocket] = set()

    @app.get("/")
    def index() -> FileResponse:
        return FileResponse(STATIC / "demo.html")

    @app.get("/api/view")
    def view() -> dict:
        return session.view()

    async def broadcast() -> None:
        view = await run_in_threadpool(session.view)
        for ws in list(pages):
            try:
                await ws.send_json(view)
            except Exception:  # a page that went away
                pages.discard(ws)

    @app.websocket("/ws")
    async def socket(ws: WebSocket) -> None:
        await ws.accept()
        pages.add(ws)
        await ws.send_json(await run_in_threadpool(session.view))
        try:
            while True:
                text = await ws.receive_text()
                try:
                    msg = json.loads(text)
                    if not isinstance(msg, dict) or not isinstance(msg.get("op"), str):
                        raise ClickError("a message must be a JSON object with an `op`")
                    op = msg["op"]
                    if op == "act":
                        if "grasp" not in msg or "place" not in msg:
                            raise ClickError("`act` needs `grasp` and `place` pixels")
                        result = await run_in_threadpool(session.act, msg["grasp"], msg["place"])
                    elif op == "check":  # the first click: is this grasp one an action can start from?
                        if "grasp" not in msg:
                            raise ClickError("`check` needs `grasp` pixels")
                        await ws.send_json({"op": "checked", **await run_in_threadpool(session.check_grasp, msg["grasp"])})
                        continue
                    elif op == "keep":
                        result = await run_in_threadpool(session.keep)
                    elif op == "discard":
                        result = await run_in_threadpool(session.discard)
                    else:
                        raise ClickError(f"unknown op {op!r} (check, act, keep or discard)")
                except json.JSONDecodeError as e:
                    await ws.send_json({"op": "error", "message": f"malformed message: not JSON ({e.msg})"})
                    continue
                except (ClickError, ValueError) as e:
                    await ws.send_json({"op": "error", "message": str(e)})
                    continue
                if not result.get("ok", True):
                    await ws.send_json({"op": "error", "message": result["message"]})
                await broadcast()
        except WebSocketDisconnect:
            pass
        finally:
            pages.discard(ws)

    return app
