"""The FastAPI app over one map: /health, /query, /add, /metadata, /stats, the page and its thumbnails.

The map (and its model) is opened once. Queries run concurrently (FastAPI runs these handlers
in its thread pool); adds are one at a time (the map's writer thread lock and file lock). Both
do what ``map query`` and ``map add`` do (:mod:`mrnetvlad.pipelines.maps`): a query may re-rank
by the map's patches (``rerank``), and images added to a map with patches get theirs.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated

import numpy as np
from fastapi import FastAPI, File, Form, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.maps import Map, map_info, store
from mrnetvlad.maps.metadata import check_name, parse_metadata_json, parse_metadata_updates
from mrnetvlad.pipelines.map_patches import query_settings
from mrnetvlad.pipelines.maps import add_images, match_document
from mrnetvlad.service.uploads import (
    ServiceError,
    SizeLimit,
    check_upload_targets,
    query_names,
    save_uploads,
    upload_folder,
)


@dataclass
class ServiceSettings:
    """Settings of ``mrnetvlad serve``."""

    max_upload_bytes: int = 20 * 1024 * 1024
    max_top_k: int = 100
    max_rerank_k: int = 100  # the most candidates a query may re-rank by patches
    image_root: str | None = None  # thumbnails; default: the map's image root
    batch_size: int = 8


class Latencies:
    """Per-image latencies of the last requests, for /stats."""

    def __init__(self, keep: int = 2000) -> None:
        self._lock = threading.Lock()
        self._values: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=keep))

    def record(self, kind: str, seconds: float, images: int) -> None:
        with self._lock:
            self._values[kind].extend([seconds / max(1, images)] * max(1, images))

    def summary(self) -> dict:
        with self._lock:
            items = {k: np.asarray(v) for k, v in self._values.items() if v}
        return {k: {"count": int(len(v)), **{f"p{p}": round(float(np.percentile(v, p)) * 1000, 2) for p in (50, 90, 99)}}
                for k, v in items.items()}


def create_app(m: Map, settings: ServiceSettings | None = None) -> FastAPI:
    """The service's app over opened map ``m``."""
    settings = settings or ServiceSettings()
    app = FastAPI(title="mrnetvlad place recognition", version="1",
                  description=f"Queries and additions against map {m.root} ({m.variant}, model {m.fingerprint}).")
    latencies = Latencies()
    image_root = Path(settings.image_root) if settings.image_root else m.image_root
    uploads = m.root / store.UPLOADS

    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, err: ServiceError):
        return JSONResponse(err.body(), status_code=err.status)

    @app.exception_handler(MRNetVLADError)
    async def _map_error(request: Request, err: MRNetVLADError):  # an empty map (409), a broken one (503): JSON
        return JSONResponse({"error": str(err), "field": None}, status_code=err.status)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, err: StarletteHTTPException):
        return JSONResponse({"error": str(err.detail), "field": None}, status_code=err.status_code)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, err: RequestValidationError):
        first = (err.errors() or [{}])[0]
        loc = [str(x) for x in first.get("loc", ()) if x not in ("body", "query", "path")]
        field = loc[0] if loc else None
        return JSONResponse({"error": f"{field}: {first.get('msg', 'invalid')}", "field": field}, status_code=422)

    @app.get("/health")
    def health() -> dict:
        """Liveness and the number of images in the map."""
        m.refresh()  # every answer is of the map as committed (another process may add): one SQLite read
        return {"status": "ok", "images": m.count}

    @app.post("/query")
    def query(images: Annotated[list[UploadFile] | None, File()] = None, top_k: Annotated[int, Form()] = 5,
              rerank: Annotated[str | None, Form()] = None) -> dict:
        """Top matches of each uploaded image (multipart field ``images``), as ``map query``;
        ``rerank`` (``patches[:KEY=VALUE,...]``) re-ranks the top K by the map's patches."""
        if not 1 <= top_k <= settings.max_top_k:
            raise ServiceError(422, "top_k", f"top_k: expected 1..{settings.max_top_k}, got {top_k}")
        rerank_settings = None
        if rerank:
            try:
                rerank_settings = query_settings(m, rerank)
            except MRNetVLADError as err:
                # the CLI's messages name its flag; here the field is the form's
                raise ServiceError(400, "rerank", str(err).replace("--rerank", "rerank")) from None
            if rerank_settings.k > settings.max_rerank_k:
                raise ServiceError(422, "rerank", f"rerank k: expected 1..{settings.max_rerank_k}, "
                                                  f"got {rerank_settings.k}")
        start = time.perf_counter()
        with upload_folder() as tmp:
            files = save_uploads(images, Path(tmp))
            m.refresh()  # another process may have added images
            paths = [f.path for f in files]
            desc = m.describe(paths, settings.batch_size)
            doc = match_document(m, desc, query_names(files), paths, top_k, rerank_settings,
                                 settings.batch_size)
        latencies.record("query+rerank" if rerank else "query", time.perf_counter() - start, len(files))
        return doc

    @app.post("/add")
    def add(images: Annotated[list[UploadFile] | None, File()] = None,
            metadata: Annotated[str | None, Form()] = None) -> dict:
        """Append uploaded images (names: their file names, or ``name`` in ``metadata``)."""
        start = time.perf_counter()
        with upload_folder() as tmp:
            files = save_uploads(images, Path(tmp))
            try:
                names = [check_name(f.filename, f"images[{i}]") if f.filename else "" for i, f in enumerate(files)]
            except MRNetVLADError as err:
                raise ServiceError(400, "images", str(err)) from None
            try:
                names, records = parse_metadata_json(metadata, names)  # a record's name replaces the file's
            except MRNetVLADError as err:
                raise ServiceError(400, "metadata", str(err)) from None
            if "" in names:  # stored as 'upload-0' before, a name nobody gave (and a 409 for the next)
                raise ServiceError(400, "images", f"images[{names.index('')}]: sent without a file name; give one "
                                   "(or a 'name' in metadata)")
            try:
                with m.writer():
                    check_upload_targets(uploads, names)  # under the lock: no other add copies meanwhile
                    m.check_new_names(names)  # a 409 copies nothing
                    # the copies before the commit, under the lock: a kill between them left a committed
                    # image without its thumbnail, and an add after the lock a clashing name through
                    store.keep_uploads(m.root, [(name, f.path) for name, f in zip(names, files, strict=True)])
                    try:
                        added = add_images(m, [f.path for f in files], names, records, settings.batch_size)
                    except BaseException:
                        store.remove_uploads(m.root, names)
                        raise
            except MRNetVLADError as err:  # 409 a clash, 403 not ours to change, 503 a broken map (no field)
                raise ServiceError(err.status, "images" if err.status < 500 else None, str(err)) from None
        latencies.record("add", time.perf_counter() - start, len(files))
        return {"added": added, "images": m.count}

    @app.post("/metadata")
    def metadata(metadata: Annotated[str | None, Form()] = None) -> dict:
        """Change the metadata of images in the map: ``metadata`` a JSON list of objects, each
        with a ``name`` and the fields to set (null clears one), all or none."""
        if metadata is None:  # a JSON body instead of the form was "not valid JSON (Expecting value ...)"
            raise ServiceError(422, "metadata", "metadata: missing; send it as the multipart form field 'metadata' "
                               "(a JSON list of objects, each with a name and the fields to set), not as the body")
        try:
            records = parse_metadata_updates(metadata)
            changed = m.set_metadata(records)
        except MRNetVLADError as err:  # 404 a name not in the map, 503 a broken map (no field)
            raise ServiceError(err.status, "metadata" if err.status < 500 else None, str(err)) from None
        return {"changed": changed, "images": m.count}

    @app.get("/stats")
    def stats() -> dict:
        """Images, model, index and per-image latency percentiles (ms) of recent requests."""
        m.refresh()
        info = map_info(m)
        return {"images": m.count, "model_fingerprint": m.fingerprint, "variant": m.variant, "model": info["model"],
                "index": info["index"], "threshold": m.threshold, "latency_ms_per_image": latencies.summary()}

    @app.get("/image/{name:path}")
    def image(name: str):
        """The map image ``name`` (thumbnails of the page): from the uploads or the image root."""
        try:
            name = check_name(name)
        except MRNetVLADError as err:
            raise ServiceError(400, "name", str(err)) from None
        m.refresh()
        if name not in {r["name"] for r in m.rows()}:
            raise ServiceError(404, "name", f"name {name!r}: not in the map")
        for base in (uploads, image_root):
            if base is None:
                continue
            path = (base / name).resolve()
            if path.is_file() and path.is_relative_to(base.resolve()):
                return FileResponse(path)
        raise ServiceError(404, "name", f"name {name!r}: no image file for it (no image root, or the file moved)")

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page() -> str:
        return (resources.files("mrnetvlad.service") / "page.html").read_text(encoding="utf-8")

    if settings.max_upload_bytes:
        app.add_middleware(SizeLimit, limit=settings.max_upload_bytes)
    return app
