"""``retnav-console``: the console's local web server (Starlette on uvicorn).

Routes (JSON in and out; a refusal is ``{"error": message}`` with status 400, 404 or 409):

* ``GET /``: the page; ``GET /static/...``: its files, and nothing outside that folder.
* ``GET /api/state``: the newest state (phase, overlays, plots, the last scored trial).
* ``GET /api/frame.jpg``: the newest microscope frame.
* ``WS /ws``: the live stream, a JSON state then its JPEG frame, at most the camera rate;
  a slow viewer gets the newest frame when it is ready for one, and never holds the world.
* ``POST /api/click`` ``{"u": px, "v": px}``: navigate to that goal pixel.
* ``POST /api/stop``, ``/api/retract``, ``/api/resume``.
* ``POST /api/drift`` ``{"dx_mm": .., "dy_mm": ..}`` (both optional): move the eye.
* ``POST /api/configure`` ``{"eye": "intact"|"open_sky", "seed": n, "predictor":
  "oracle"|"network", "predictor_path": dir}`` (each optional): a fresh world.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import sys
import threading
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from retnav.console.config import ConsoleApp, ConsoleRefused, register
from retnav.console.session import ConsoleSession

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"
#: The requests a POST may name, and the session method that answers each.
POST_ACTIONS = ("click", "stop", "retract", "resume", "drift", "configure")


def make_app(session: ConsoleSession, allowed_hosts: list[str] | None = None) -> Any:
    """The Starlette application over a started :class:`ConsoleSession` (closed when the
    server shuts down).

    ``allowed_hosts``: the Host headers answered (the others get 400: a page on another site
    that rebinds its name to 127.0.0.1 cannot drive the needle); None answers any. POSTs must
    be ``application/json`` (a plain cross-site form cannot send that) and a WebSocket whose
    Origin is another site is closed."""
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocket, WebSocketDisconnect

    async def index(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "index.html")

    async def state(request: Request) -> Response:
        return JSONResponse(session.latest()[2])

    async def frame(request: Request) -> Response:
        return Response(session.latest()[1], media_type="image/jpeg",
                        headers={"Cache-Control": "no-store"})

    async def action(request: Request) -> Response:
        name = request.path_params["name"]
        ctype = request.headers.get("content-type", "")
        args, error, status = _action_args(name, ctype, await request.body())
        if error is not None:
            return JSONResponse({"error": error}, status_code=status)
        try:
            if name == "stop":
                out = session.stop()
            else:
                out = await run_in_threadpool(session.request, name, args)
        except ConsoleRefused as exc:
            return JSONResponse({"error": str(exc)}, status_code=exc.status)
        return JSONResponse(out)

    async def stream(ws: WebSocket) -> None:
        origin = ws.headers.get("origin")
        if origin and urlsplit(origin).netloc != ws.headers.get("host"):
            await ws.close(code=1008)  # another site's page: not a viewer of this console
            return
        await ws.accept()
        last = -1
        try:
            while True:
                seq, jpeg, st = session.latest()
                if seq != last and jpeg:
                    last = seq
                    await ws.send_text(json.dumps(st))
                    await ws.send_bytes(jpeg)
                await asyncio.sleep(0.01)
        except (WebSocketDisconnect, RuntimeError):
            return

    @contextlib.asynccontextmanager
    async def lifespan(app: Any) -> AsyncIterator[None]:
        yield
        session.close()

    routes = [
        Route("/", index),
        Route("/api/state", state),
        Route("/api/frame.jpg", frame),
        Route("/api/{name}", action, methods=["POST"]),
        WebSocketRoute("/ws", stream),
        Mount("/static", StaticFiles(directory=str(STATIC_DIR)), name="static"),
    ]
    middleware = []
    if allowed_hosts is not None:
        from starlette.middleware import Middleware
        from starlette.middleware.trustedhost import TrustedHostMiddleware

        middleware.append(Middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts))
    return Starlette(routes=routes, lifespan=lifespan, middleware=middleware)


def _action_args(name: str, content_type: str, raw: bytes) -> tuple[dict, str | None, int]:
    """A POST /api/{name}'s arguments from its Content-Type and body: (args, None, 200), or
    ({}, the refusal's message, its HTTP status) for an unknown action, a body that is not
    declared JSON (a plain cross-site form cannot declare it), or one that is not an object."""
    if name not in POST_ACTIONS:
        return {}, f"unknown action {name!r}: " + " | ".join(POST_ACTIONS), 404
    ctype = content_type.split(";")[0].strip().lower()
    if ctype != "application/json":
        return {}, (f"POST /api/{name} needs Content-Type: application/json, "
                    f"got {ctype or 'none'!r}"), 415
    try:
        args = json.loads(raw) if raw.strip() else {}
    except json.JSONDecodeError as exc:
        return {}, f"the body is not JSON: {exc}", 400
    if not isinstance(args, dict):
        return {}, f"the body must be a JSON object, got {args!r}", 400
    return args, None, 200


def free_port(host: str) -> int:
    """A TCP port free on ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def foxglove_bridge(session: ConsoleSession, port: int, host: str) -> Any:
    """Mirror the live frames (``/camera/image/compressed``, foxglove ``CompressedImage``) and
    the console's state (``/console/state``, JSON) to foxglove-sdk's WebSocket server, for
    the Foxglove app (open a connection to ``ws://host:port``). Returns the server; a
    daemon thread pumps the newest snapshot to it while the session runs."""
    try:
        import foxglove
        from foxglove.channels import CompressedImageChannel
        from foxglove.messages import CompressedImage, Timestamp
    except ImportError as exc:
        from retnav.errors import ConfigError

        raise ConfigError("foxglove", True, "false, or install foxglove-sdk "
                          "(pip install -e '.[foxglove]') for the live Foxglove stream") from exc
    server = foxglove.start_server(name="retnav-console", host=host, port=port)
    images = CompressedImageChannel(topic="/camera/image/compressed")
    states = foxglove.Channel(topic="/console/state", message_encoding="json")

    def pump() -> None:
        last = -1
        while session.alive:
            seq, jpeg, st = session.latest()
            if seq != last and jpeg:
                last = seq
                t = float(st.get("t", 0.0))
                t_ns = int(round(t * 1e9))
                ts = Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
                images.log(CompressedImage(timestamp=ts, frame_id="camera", data=jpeg,
                                           format="jpeg"), log_time=t_ns)
                states.log(json.dumps(st), log_time=t_ns)
            time.sleep(0.01)

    threading.Thread(target=pump, name="retnav-console-foxglove", daemon=True).start()
    return server


def serve(app: ConsoleApp, overrides: list[str]) -> None:
    """Run the console until Ctrl-C: the world's thread, the web server, the URL printed."""
    import uvicorn

    port = app.port or free_port(app.host)
    if not app.loopback:
        log.warning("the console listens on %s: reachable from other machines", app.host)
    session = ConsoleSession(app, overrides)
    session.start()
    fox = foxglove_bridge(session, app.foxglove_port, app.host) if app.foxglove else None
    if fox is not None:
        print(f"foxglove: ws://{app.host}:{app.foxglove_port} (Foxglove app: open connection)",
              flush=True)
    print(f"retnav console: http://{app.host}:{port}/  (Ctrl-C to quit)", flush=True)
    try:
        hosts = ["127.0.0.1", "localhost"] if app.loopback else None
        uvicorn.run(make_app(session, hosts), host=app.host, port=port, log_level="warning",
                    ws="websockets")
    finally:
        session.close()
        if fox is not None:
            fox.stop()
    print("retnav console: stopped", flush=True)


def main() -> Any:
    """Console entry point ``retnav-console`` (Hydra overrides)."""
    from retnav.configs import entry_point

    register()

    @entry_point("console")
    def _run(app: ConsoleApp) -> None:
        app.validate()
        serve(app, [a for a in sys.argv[1:] if "=" in a and not a.startswith("-")])

    return _run()


if __name__ == "__main__":
    main()
