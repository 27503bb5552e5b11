"""Request checks of the service: the size limit, uploaded images, JSON errors naming the field."""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from mrnetvlad.data.images import IMAGE_EXTENSIONS, load_image
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.names import numbered


class ServiceError(Exception):
    """A bad request: HTTP ``status`` and a JSON body ``{"error": message, "field": field}``."""

    def __init__(self, status: int, field: str | None, message: str) -> None:
        super().__init__(" ".join(str(message).split()))
        self.status = status
        self.field = field

    def body(self) -> dict:
        return {"error": str(self), "field": self.field}


class SizeLimit:
    """ASGI middleware refusing request bodies over ``limit`` bytes (413, before parsing)."""

    def __init__(self, app, limit: int) -> None:
        self.app = app
        self.limit = int(limit)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._refuse(send)
        seen, exceeded, refused = 0, False, False

        async def counted():
            nonlocal seen, exceeded
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.limit:
                exceeded = True  # a body without Content-Length: stop reading, answer 413 below
                raise _TooLarge
            return message

        async def guarded_send(message):
            nonlocal refused
            if not exceeded:
                return await send(message)
            if not refused:  # whatever the app answers to the cut body, the client gets the 413
                refused = True
                await self._refuse(send)

        try:
            await self.app(scope, counted, guarded_send)
        except _TooLarge:
            if not refused:
                await self._refuse(send)

    async def _refuse(self, send) -> None:
        body = json.dumps(ServiceError(413, "images", f"request larger than the service's upload limit of "
                                       f"{self.limit} bytes (serve --max-upload-mb)").body()).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


@dataclass
class Upload:
    """One uploaded image: its file name as sent ("" when none was), and where it was saved for decoding."""

    filename: str
    path: Path


def query_names(files: list[Upload]) -> list[str]:
    """The names a query's results carry: each upload's base name, or the names as sent where
    base names repeat (``a/x.jpg`` and ``b/x.jpg`` both came back as ``x.jpg``), numbered
    ``#2``... where even those do (``upload-I`` for a file sent without a name)."""
    names = [PurePosixPath(f.filename).name or f"upload-{i}" for i, f in enumerate(files)]
    if len(set(names)) < len(names):
        names = [f.filename or n for f, n in zip(files, names, strict=True)]
    return numbered(names)


def save_uploads(files, folder: Path, field: str = "images") -> list[Upload]:
    """Save uploaded files into ``folder`` under safe names and check each is a readable image."""
    if not files:
        raise ServiceError(400, field, f"{field}: no image uploaded (send one or more files in field '{field}')")
    out = []
    for i, f in enumerate(files):
        name = f.filename or ""  # as sent ("" none: an add refuses it, a query calls it upload-I)
        data = f.file.read()
        if not data:
            raise ServiceError(400, field, f"{field}[{i}] {name!r}: empty file")
        suffix = PurePosixPath(name).suffix.lower()
        path = Path(folder) / f"{i}{suffix if suffix in IMAGE_EXTENSIONS else '.img'}"
        path.write_bytes(data)
        try:
            load_image(path)
        except MRNetVLADError:
            raise ServiceError(400, field, f"{field}[{i}] {name!r}: not a readable image (corrupt or not an image file)") from None
        out.append(Upload(name, path))
    return out


def upload_folder() -> tempfile.TemporaryDirectory:
    """A temporary folder for one request's uploads (removed afterwards)."""
    return tempfile.TemporaryDirectory(prefix="mrnetvlad-upload-")


def check_upload_targets(uploads: Path, names: list[str]) -> None:
    """Refuse (409, before the add commits) names whose copy under ``uploads`` could not be
    made: under an upload that is a file (``a.jpg/b.jpg`` after ``a.jpg``), onto an upload
    folder (``sub`` after ``sub/x.jpg``), or both ways within the request. A copy that failed
    after the commit answered 500 for an image the map had taken."""
    new = set(names)
    for i, name in enumerate(names):
        target = uploads / name
        parents = [str(p) for p in PurePosixPath(name).parents if str(p) != "."]
        clash = next((p for p in parents if p in new or (uploads / p).is_file()), None)
        if clash is not None or target.is_dir():
            other = clash if clash is not None else f"{name}/..."
            raise ServiceError(409, "images", f"images[{i}] {name!r}: clashes with the image {other!r} (one name "
                               "would be the folder of the other); rename it")

