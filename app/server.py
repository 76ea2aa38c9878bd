"""FastAPI app of the operator console: REST + websockets over the cell service, the operator page at `/`.

The app is thin: handlers validate (pydantic), call one `CellService` method and map its exceptions to
HTTP codes (NotAvailable 503, NotOperator 409, unknown file 404, bad value 400; a malformed body is
FastAPI's 422 with reasons). The viser server is started and stopped in the lifespan, in this process.
Bound to anything but localhost, every /api and /ws call needs the token (`Authorization: Bearer T`,
`X-Token: T` or `?token=T`; the page passes on the `?token=` it was opened with).
"""

from __future__ import annotations

import asyncio
import json
import secrets
from collections.abc import Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles

from app import api_models as m
from app.service import CellService, NotAvailable, NotOperator, is_local

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
VERSION = "0.1.0"


def create_app(
    service: CellService,
    *,
    host: str = "127.0.0.1",
    token: str | None = None,
    viser_port: int | None = 8080,
    telemetry_hz: float = 10.0,
    console_factory: Callable[[CellService], Any] | None = None,
) -> FastAPI:
    """Build the app. `console_factory(service)` returns an object with `start()`/`stop()` (the viser
    console) run in the lifespan; None runs without the 3D view (API tests)."""
    if telemetry_hz <= 0 or telemetry_hz > 100:
        raise ValueError(f"telemetry_hz must be in (0, 100], got {telemetry_hz}")
    if not is_local(host) and not token:
        raise ValueError(f"host {host!r} is not localhost: a token is required")
    state: dict[str, Any] = {"console": None}

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        service.start()
        if console_factory is not None:
            state["console"] = console_factory(service)
            state["console"].start()
        try:
            yield
        finally:
            if state["console"] is not None:
                state["console"].stop()
                state["console"] = None
            service.stop()

    app = FastAPI(
        title="RoPotter console",
        version=VERSION,
        description="Operator console of the RoPotter pottery cell: state, recording, rollout, e-stop, teleop.",
        lifespan=lifespan,
    )
    app.state.service = service

    def _token_ok(given: str | None) -> bool:
        return token is None or (given is not None and secrets.compare_digest(given, token))

    def auth(
        authorization: str | None = Header(default=None),
        x_token: str | None = Header(default=None),
        token_q: str | None = Query(default=None, alias="token"),
    ) -> None:
        given = x_token or token_q
        if authorization and authorization.lower().startswith("bearer "):
            given = authorization[7:].strip()
        if not _token_ok(given):
            raise HTTPException(401, "a valid token is required (printed when the console started)")

    def client_id(x_client_id: str | None = Header(default=None)) -> str | None:
        return x_client_id

    def call(fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except NotAvailable as e:
            raise HTTPException(503, str(e)) from e
        except NotOperator as e:
            raise HTTPException(409, str(e)) from e
        except FileNotFoundError as e:
            raise HTTPException(404, str(e).strip("'\"")) from e
        except ValueError as e:
            raise HTTPException(400, str(e)) from e

    api = [Depends(auth)]

    @app.get("/api/health", response_model=m.Health, tags=["state"])
    def health() -> m.Health:
        comps = [m.ComponentStatus(name=c.name, available=c.available, detail=c.detail) for c in service.component_list()]
        return m.Health(ok=True, version=VERSION, components=comps, viser_port=viser_port, token_required=token is not None)

    @app.get("/api/state", response_model=m.StateResponse, dependencies=api, tags=["state"])
    def get_state() -> dict:
        return service.state_dict()

    @app.post("/api/estop", response_model=m.Message, dependencies=api, tags=["safety"])
    def estop(body: m.EstopBody | None = None) -> m.Message:
        service.trigger_estop((body or m.EstopBody()).reason)
        return m.Message(detail="e-stop latched")

    @app.post("/api/estop/reset", response_model=m.Message, dependencies=api, tags=["safety"])
    def estop_reset(cid: str | None = Depends(client_id)) -> m.Message:
        call(lambda: service.reset_estop(cid))
        return m.Message(detail="e-stop reset")

    @app.post("/api/recording/start", response_model=m.Message, dependencies=api, tags=["recording"])
    def rec_start(body: m.RecordStartBody | None = None, cid: str | None = Depends(client_id)) -> m.Message:
        name = call(lambda: service.start_recording((body or m.RecordStartBody()).name, cid))
        return m.Message(detail=f"recording {name}")

    @app.post("/api/recording/stop", response_model=m.Message, dependencies=api, tags=["recording"])
    def rec_stop(cid: str | None = Depends(client_id)) -> m.Message:
        return m.Message(detail=str(call(lambda: service.stop_recording(cid))))

    @app.post("/api/recording/discard", response_model=m.Message, dependencies=api, tags=["recording"])
    def rec_discard(cid: str | None = Depends(client_id)) -> m.Message:
        call(lambda: service.discard_recording(cid))
        return m.Message(detail="discarded")

    @app.post("/api/recording/label", response_model=m.Message, dependencies=api, tags=["recording"])
    def rec_label(body: m.LabelBody, cid: str | None = Depends(client_id)) -> m.Message:
        call(lambda: service.label(body.label, body.episode, cid))
        return m.Message(detail=f"labelled {body.label}")

    @app.post("/api/clay/reset", response_model=m.Message, dependencies=api, tags=["cell"])
    def clay_reset(body: m.ResetBody, cid: str | None = Depends(client_id)) -> m.Message:
        call(lambda: service.reset_clay(body.mass_kg, body.task, cid))
        return m.Message(detail=f"clay reset: {body.mass_kg * 1e3:.0f} g, task {body.task}")

    @app.get("/api/checkpoints", response_model=list[m.CheckpointInfo], dependencies=api, tags=["rollout"])
    def checkpoints() -> list[dict]:
        return service.checkpoints()

    @app.post("/api/rollout/start", response_model=m.Message, dependencies=api, tags=["rollout"])
    def rollout_start(body: m.RolloutStartBody, cid: str | None = Depends(client_id)) -> m.Message:
        call(lambda: service.start_rollout(body.checkpoint, cid))
        return m.Message(detail=f"rollout of {body.checkpoint} started")

    @app.post("/api/rollout/stop", response_model=m.Message, dependencies=api, tags=["rollout"])
    def rollout_stop(cid: str | None = Depends(client_id)) -> m.Message:
        call(lambda: service.stop_rollout(cid))
        return m.Message(detail="rollout stopped")

    @app.get("/api/sessions", response_model=list[m.SessionInfo], dependencies=api, tags=["sessions"])
    def sessions() -> list[dict]:
        return service.sessions()

    @app.get("/api/sessions/{name}/download", dependencies=api, tags=["sessions"])
    def session_download(name: str) -> StreamingResponse:
        fname, chunks = call(lambda: service.session_archive(name))
        return StreamingResponse(
            chunks, media_type="application/octet-stream", headers={"Content-Disposition": f'attachment; filename="{fname}"'}
        )

    @app.get("/api/control", response_model=m.ControlStatus, dependencies=api, tags=["control"])
    def control() -> dict:
        return {**service.arbiter.status(), "watchers": service.watchers}

    @app.post("/api/control/request", response_model=m.Message, dependencies=api, tags=["control"])
    def control_request(body: m.ClientBody) -> m.Message:
        return m.Message(detail=service.arbiter.request(body.client_id))

    @app.post("/api/control/grant", response_model=m.Message, dependencies=api, tags=["control"])
    def control_grant(body: m.GrantBody) -> m.Message:
        call(lambda: service.arbiter.grant(body.client_id, body.to))
        return m.Message(detail=f"control granted to {body.to}")

    @app.post("/api/control/release", response_model=m.Message, dependencies=api, tags=["control"])
    def control_release(body: m.ClientBody) -> m.Message:
        call(lambda: service.arbiter.release(body.client_id))
        service.teleop_disconnected(body.client_id)
        return m.Message(detail="control released")

    @app.post("/api/control/take", response_model=m.Message, dependencies=api, tags=["control"])
    def control_take(body: m.TakeBody) -> m.Message:
        call(lambda: service.arbiter.take(body.client_id))
        return m.Message(detail="control taken")

    async def ws_auth(ws: WebSocket) -> bool:
        given = ws.query_params.get("token") or ws.headers.get("x-token")
        if not _token_ok(given):
            await ws.close(code=4401, reason="a valid token is required")
            return False
        return True

    @app.websocket("/ws/telemetry")
    async def ws_telemetry(ws: WebSocket) -> None:
        """Pushes the state (as /api/state) at up to `telemetry_hz`, only when it changed (and once a second)."""
        if not await ws_auth(ws):
            return
        await ws.accept()
        service.watchers += 1
        last_seq, last_sent = -1, 0.0
        loop = asyncio.get_running_loop()
        try:
            while True:
                st = service.state_dict()
                now = loop.time()
                if st["seq"] != last_seq or now - last_sent > 1.0:
                    await ws.send_text(json.dumps({"type": "state", **st}, default=float))
                    last_seq, last_sent = st["seq"], now
                try:  # also notices a closed socket promptly; clients may send pings
                    msg = await asyncio.wait_for(ws.receive_text(), timeout=1.0 / telemetry_hz)
                    data = _loads(msg)
                    if data.get("type") == "ping":
                        await ws.send_text(json.dumps({"type": "pong", "t_client": data.get("t_client")}))
                except TimeoutError:
                    pass
        except WebSocketDisconnect:
            pass
        finally:
            service.watchers -= 1

    @app.websocket("/ws/teleop")
    async def ws_teleop(ws: WebSocket) -> None:
        """Browser teleop. Messages: {"type": "teleop", ...} (ropotter_core.teleop browser message) and
        {"type": "ping", "t_client": ms}. A disconnect drops the client's input: the arm holds."""
        if not await ws_auth(ws):
            return
        cid = ws.query_params.get("client_id")
        if not cid or len(cid) > 64:
            await ws.close(code=4400, reason="client_id query parameter (1-64 chars) is required")
            return
        await ws.accept()
        service.arbiter.connected(cid, +1)
        try:
            while True:
                data = _loads(await ws.receive_text())
                kind = data.get("type")
                if kind == "ping":
                    await ws.send_text(json.dumps({"type": "pong", "t_client": data.get("t_client")}))
                    continue
                if kind == "malformed":
                    await ws.send_text(json.dumps({"type": "error", "detail": "message is not a JSON object"}))
                    continue
                if kind != "teleop":
                    await ws.send_text(json.dumps({"type": "error", "detail": f"unknown message type {kind!r}"}))
                    continue
                try:
                    ack = service.teleop(data, cid)
                    await ws.send_text(json.dumps({"type": "ack", **ack}, default=float))
                except (ValueError, NotOperator, NotAvailable) as e:
                    await ws.send_text(json.dumps({"type": "error", "detail": str(e)}))
        except WebSocketDisconnect:
            pass
        finally:
            service.arbiter.connected(cid, -1)
            service.teleop_disconnected(cid)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html")

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.exception_handler(json.JSONDecodeError)
    async def _bad_json(_: Request, exc: json.JSONDecodeError) -> JSONResponse:
        return JSONResponse({"detail": f"malformed JSON: {exc}"}, status_code=422)

    return app


def _loads(text: str) -> dict:
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        return {"type": "malformed"}
    return data if isinstance(data, dict) else {"type": "malformed"}
