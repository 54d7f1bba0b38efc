"""HTTP routes, the bearer token and the upload limit of `omnieqa serve` (FastAPI; the schema is at /docs).

Every route except /healthz needs the token when the server has one: `Authorization: Bearer <token>`, or the
cookie that opening any page with `?token=<token>` once sets (so a browser can show /docs, the page and its
images). Without a token the server refuses to bind anywhere but a loopback address; `auth.check_token` says which
tokens are refused (empty or blank ones everywhere, shorter than 16 characters off loopback).
"""

from __future__ import annotations

import hmac
from contextlib import asynccontextmanager
from importlib import resources
from typing import Optional
from urllib.parse import urlencode

import cv2
import numpy as np
from fastapi import FastAPI, File, Form, Query, Request, UploadFile
from fastapi.responses import JSONResponse, RedirectResponse, Response
from pydantic import BaseModel, Field

from ..answer import AnswerError
from ..collector import work_begins
from ..config import preset_names
from ..errors import OmniEQAError
from ..report import THUMB_W, footprint_thumbnail
from ..views import CandidateView, read_frame
from .auth import check_token
from .core import Service, selection_json
from .store import NotFound, ServiceError, parse_pose

COOKIE = "omnieqa_token"
PUBLIC = ("/healthz",)


class Question(BaseModel):
    question: str = Field(..., description="The question about the episode.")
    method: Optional[str] = Field(None, description="Preset (ours, rag-blip-cube, mmr, ...) or a variant "
                                  "(mmr:similarity=cosine), as `select --method` [default: the server's].")
    k: Optional[int] = Field(None, ge=1, description="How many views [default: the preset's].")
    gamma: Optional[float] = Field(None, description="DAGS threshold on the match probability, in [0, 1].")
    tau: Optional[float] = Field(None, description="DAGS similarity threshold, a cosine in [-1, 1].")
    scores: bool = Field(False, description="Include every candidate's scores.")


class OpenFolder(BaseModel):
    path: str = Field(..., description="Episode folder, video file or ROS bag, inside the cache or a --data folder "
                                       "(relative: to the cache); a recording is sampled at 1 frame per second.")
    id: Optional[str] = Field(None, description="Episode id [default: the folder's name].")


class BodyLimit:
    """ASGI middleware: a request body above `limit` bytes gets 413 before the route runs (counted as it
    arrives, so a missing or false Content-Length does not get around it)."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            return await self._refuse(send, int(declared))
        chunks, total, more = [], 0, True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunks.append(message.get("body", b""))
            total += len(chunks[-1])
            if total > self.limit:
                return await self._refuse(send, total)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        replayed = False

        async def replay():
            nonlocal replayed
            if replayed:
                return await receive()
            replayed = True
            return {"type": "http.request", "body": body, "more_body": False}

        return await self.app(scope, replay, send)

    async def _refuse(self, send, size: int):
        response = JSONResponse({"error": f"request body of {size} bytes or more is over this server's upload "
                                          f"limit of {self.limit} bytes (--max-upload-mb)"}, status_code=413)
        await response({"type": "http"}, None, send)


def _image(image: np.ndarray, suffix: str = ".png") -> Response:
    """An RGB uint8 (H, W, 3) array as a PNG (or JPEG) response; a stored frame never changes, so neither do
    its images."""
    _, data = cv2.imencode(suffix, cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR))
    return Response(data.tobytes(), media_type="image/png" if suffix == ".png" else "image/jpeg",
                    headers={"Cache-Control": "private, max-age=3600"})


def create_app(service: Service, token: str | None = None, max_upload_bytes: int = 32 << 20) -> FastAPI:
    """The FastAPI app over a Service; the encoder runs while the app does. token None: no authentication (the
    caller binds it to loopback only); an empty or blank token is refused (ParameterError), never taken as none."""
    check_token(token)

    @asynccontextmanager
    async def lifespan(_app):
        service.start()
        yield
        service.stop()

    app = FastAPI(title="omnieqa", version="0.1.0", lifespan=lifespan,
                  description="Stream 360-degree frames into episodes; ask questions about them any time.")
    app.add_middleware(BodyLimit, limit=max_upload_bytes)
    _require_token(app, token)  # added last, so it runs first: no body is read for a request without the token
    _error_replies(app)
    _info_routes(app, service, max_upload_bytes)
    _episode_routes(app, service)
    _image_routes(app, service)
    _question_routes(app, service)
    return app


def _require_token(app: FastAPI, token: str | None) -> None:
    """Refuse (401) every request but PUBLIC ones that lacks the token (header or cookie); a GET with
    `?token=<token>` sets the cookie and redirects to the same URL without it."""

    @app.middleware("http")
    async def require_token(request: Request, call_next):
        if token is None or request.url.path in PUBLIC:
            return await call_next(request)
        header = request.headers.get("authorization", "")
        given = header[7:] if header.lower().startswith("bearer ") else request.cookies.get(COOKIE, "")
        if hmac.compare_digest(given.encode(), token.encode()):
            return await call_next(request)
        query = request.query_params.get("token")
        if request.method == "GET" and query is not None and hmac.compare_digest(query.encode(), token.encode()):
            rest = urlencode([(k, v) for k, v in request.query_params.multi_items() if k != "token"])
            response = RedirectResponse(request.url.path + (f"?{rest}" if rest else ""), status_code=303)
            response.set_cookie(COOKIE, token, httponly=True, samesite="strict")
            return response
        return JSONResponse({"error": "this server needs its token: send 'Authorization: Bearer <token>' (or open "
                                      "/?token=<token> once in a browser)"}, status_code=401,
                            headers={"WWW-Authenticate": "Bearer"})


def _error_replies(app: FastAPI) -> None:
    """The project's errors as JSON replies: a ServiceError with its status, an answerer's failure 502, any other
    bad input 422."""

    @app.exception_handler(ServiceError)
    async def service_error(_request, exc: ServiceError):
        return JSONResponse({"error": str(exc)}, status_code=exc.status)

    @app.exception_handler(AnswerError)
    async def answer_error(_request, exc: AnswerError):
        return JSONResponse({"error": f"the answerer failed: {exc}"}, status_code=502)

    @app.exception_handler(OmniEQAError)
    async def user_error(_request, exc: OmniEQAError):
        return JSONResponse({"error": str(exc)}, status_code=422)


def _info_routes(app: FastAPI, service: Service, max_upload_bytes: int) -> None:
    """/healthz, /info and the web page."""
    page = resources.files("omnieqa.service").joinpath("page")

    @app.get("/healthz")
    def healthz() -> dict:
        """Liveness; the only route that needs no token."""
        return {"status": "ok"}

    @app.get("/info")
    def info() -> dict:
        """The served model, method, answerer and limits."""
        cfg = service.config
        return {"model": cfg.model, "method": cfg.method, "methods": preset_names(),
                "answerer": service.answerer and service.answerer.spec,
                "face_size": cfg.face_size, "batch_frames": cfg.batch_frames, "max_upload_bytes": max_upload_bytes}

    @app.get("/", include_in_schema=False)
    def index():
        return Response(page.joinpath("index.html").read_bytes(), media_type="text/html")

    @app.get("/page/{name}", include_in_schema=False)
    def asset(name: str):
        types = {"app.js": "text/javascript", "style.css": "text/css"}
        if name not in types:
            raise NotFound(f"no page file {name!r}")
        return Response(page.joinpath(name).read_bytes(), media_type=types[name])


def _episode_routes(app: FastAPI, service: Service) -> None:
    """Listing, opening and describing episodes, and adding frames to them."""

    @app.get("/episodes")
    def list_episodes() -> list[dict]:
        """Every episode with its frame counts."""
        return [s.summary() for s in list(service.stores.values())]

    @app.post("/episodes/open", status_code=201)
    def open_folder(body: OpenFolder) -> dict:
        """Serve an on-disk episode folder (frames in time order, or OpenEQA's NNNNN-rgb.png layout), a video file
        or a ROS bag."""
        return service.open_folder(body.path, body.id).summary()

    @app.get("/episodes/{episode_id}")
    def episode(episode_id: str) -> dict:
        """Frames stored and encoded, and the memory's size on disk."""
        return service.store(episode_id).summary()

    @app.post("/episodes/{episode_id}/frames", status_code=201)
    def add_frame(episode_id: str, image: UploadFile = File(..., description="JPEG, PNG or WEBP frame."),
                  pose: Optional[str] = Form(None, description="16 numbers: row-major 4x4 camera-to-world."),
                  timestamp: Optional[float] = Form(None, description="Seconds.")) -> dict:
        """Store one frame durably (the reply comes once it is on disk) and queue it for encoding."""
        parsed = parse_pose(pose)
        return service.add_frame(episode_id, image.file.read(), parsed, timestamp)


def _image_routes(app: FastAPI, service: Service) -> None:
    """A frame, a view at answer resolution and a view's footprint, as images."""

    @app.get("/episodes/{episode_id}/frames/{index}.jpg")
    def frame_image(episode_id: str, index: int, width: int = Query(320, ge=16, le=4096)):
        """A frame, shrunk to `width` px."""
        frame = _frame(service, episode_id, index)
        pixels = read_frame(frame, max(1, width) // 4)
        height = max(1, round(width * pixels.shape[0] / pixels.shape[1]))
        return _image(cv2.resize(pixels, (width, height), interpolation=cv2.INTER_AREA), ".jpg")

    def _view(episode_id: str, frame: str, face: str | None) -> tuple:
        try:
            view = CandidateView.parse(frame if face is None else f"{frame}/{face}")
        except ValueError as exc:
            raise NotFound(str(exc)) from None
        store = service.store(episode_id)
        return store, view, _frame(service, episode_id, view.frame)

    @app.get("/episodes/{episode_id}/views/{frame}/{face}.png")
    @app.get("/episodes/{episode_id}/views/{frame}.png")
    def view_image(episode_id: str, frame: str, face: Optional[str] = None):
        """A view (a cube face, any named view such as a refined one, or a whole frame) at answer resolution."""
        store, view, _ = _view(episode_id, frame, face)
        return _image(service.view_pixels(store, view))

    @app.get("/episodes/{episode_id}/where/{frame}/{face}.png")
    @app.get("/episodes/{episode_id}/where/{frame}.png")
    def where_image(episode_id: str, frame: str, face: Optional[str] = None):
        """Where a view looks: its footprint on a thumbnail of its 360-degree frame."""
        _, view, stored = _view(episode_id, frame, face)
        return _image(footprint_thumbnail(read_frame(stored, THUMB_W // 4), view.face))


def _question_routes(app: FastAPI, service: Service) -> None:
    """select and ask."""

    @app.post("/episodes/{episode_id}/select")
    def select(episode_id: str, body: Question) -> dict:
        """The views `omnieqa select --json` chooses over the frames encoded so far (`frames` says how many)."""
        _, episode, result = service.select(episode_id, body.question, body.method, body.k, body.gamma, body.tau)
        return selection_json(result, episode_id, len(episode), body.scores)

    @app.post("/episodes/{episode_id}/ask")
    def ask(episode_id: str, body: Question) -> dict:
        """select, then the served answerer's answer from the selected views."""
        episode, result, reply = service.ask(episode_id, body.question, method=body.method, k=body.k,
                                             gamma=body.gamma, tau=body.tau)
        return {**selection_json(result, episode_id, len(episode), body.scores), "answer": reply.text,
                "answerer": service.answerer.spec, "prompt_tokens": reply.prompt_tokens,
                "completion_tokens": reply.completion_tokens}


def _frame(service: Service, episode_id: str, index: int):
    store = service.store(episode_id)
    if not 0 <= index < len(store.frames):
        raise NotFound(f"episode {episode_id} has {len(store.frames)} frames; there is no frame {index}")
    return store.frames[index]


def serve(config, host: str = "127.0.0.1", port: int = 8080, token: str | None = None,
          max_upload_bytes: int = 32 << 20) -> None:
    """Load the model (and answerer), then serve until interrupted; the token is checked for `host` first."""
    import uvicorn

    from ..answer import load_answerer

    check_token(token, host)
    answerer = load_answerer(config.answerer, base_url=config.base_url, device=config.device) \
        if config.answerer else None
    app = create_app(Service(config, answerer=answerer), token, max_upload_bytes)
    work_begins()  # a server runs for days: the cycle collector that start-up paused is on again
    uvicorn.run(app, host=host, port=port, log_level="warning")
