"""A small Python client of the place-recognition service (``mrnetvlad serve``), stdlib only.

>>> from mrnetvlad.client import Client
>>> c = Client("http://127.0.0.1:8000")
>>> c.health()                                   # {"status": "ok", "images": 111}
>>> doc = c.query(["q1.jpg", "q2.jpg"], top_k=5)  # {"queries": [{"name", "matches", "accepted"}, ...], ...}
>>> c.add(["new.jpg"], metadata=[{"sequence": "run2", "frame": 7}])   # {"added": 1, "images": 112}
>>> c.set_metadata([{"name": "new.jpg", "latitude": 35.68, "longitude": 139.76}])  # {"changed": 1, ...}
"""

from __future__ import annotations

import json
import mimetypes
import urllib.error
import urllib.request
import uuid
from collections.abc import Sequence
from pathlib import Path

from mrnetvlad.errors import MRNetVLADError


class ServiceError(Exception):
    """The service refused a request: HTTP ``status``, its ``error`` message and ``field``;
    ``status`` None: no answer came (no service at the address, a timeout)."""

    def __init__(self, status: int | None, error: str, field: str | None = None) -> None:
        super().__init__(f"HTTP {status}: {error}" if status is not None else error)
        self.status, self.error, self.field = status, error, field


Image = str | Path | tuple[str, bytes]  # a file, or (file name, encoded image bytes)


def sent_name(path: str | Path) -> str:
    """The name a file is sent under: a relative path as written (``seq2/0001.jpg``: the map keeps
    the folder, which told two sequences' ``0001.jpg`` apart), else its file name."""
    posix = Path(path).as_posix()
    relative = not Path(path).is_absolute() and ".." not in Path(path).parts
    return posix.removeprefix("./") if relative else Path(path).name


def encode_multipart(files: Sequence[Image], fields: dict[str, str]) -> tuple[bytes, str]:
    """A multipart/form-data body: ``files`` in field ``images``, then the text ``fields``."""
    if isinstance(files, (str, Path, bytes)):  # "q.jpg" was sent as the files q, ., j, p, g
        raise MRNetVLADError(f"images: expected a list of image files, got one {type(files).__name__} {str(files)!r}")
    boundary = uuid.uuid4().hex
    parts: list[bytes] = []
    for i, item in enumerate(files):
        name, data = (item[0], item[1]) if isinstance(item, tuple) else (sent_name(item), Path(item).read_bytes())
        if any(c in name for c in '"\\') or any(ord(c) < 32 or ord(c) == 127 for c in name):
            # sent as is, "a\r\nX: y.jpg" was stored as '"a' and 'x.jpg"; name="top_k' rewrote the form
            raise MRNetVLADError(f"images[{i}] {name!r}: a name with quotes, backslashes or control characters "
                                 "cannot be sent in a form; rename it")
        kind = mimetypes.guess_type(name)[0] or "application/octet-stream"
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="images"; filename="{name}"\r\n'
                     f"Content-Type: {kind}\r\n\r\n".encode() + data + b"\r\n")
    for key, value in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{key}"\r\n\r\n{value}\r\n'.encode())
    return b"".join(parts) + f"--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


class Client:
    """Talks to one service at ``url`` (e.g. ``http://127.0.0.1:8000``)."""

    def __init__(self, url: str = "http://127.0.0.1:8000", timeout: float = 60.0) -> None:
        self.url = url.rstrip("/")
        self.timeout = timeout

    def _request(self, path: str, body: bytes | None = None, content_type: str | None = None) -> dict:
        req = urllib.request.Request(self.url + path, data=body, method="POST" if body is not None else "GET")
        if content_type:
            req.add_header("Content-Type", content_type)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as err:
            raw = err.read()
            try:
                doc = json.loads(raw)
            except ValueError:
                doc = {"error": raw.decode(errors="replace")[:200]}
            raise ServiceError(err.code, str(doc.get("error", doc)), doc.get("field")) from None
        except (urllib.error.URLError, OSError) as err:  # connection refused, a timeout: no answer at all
            reason = getattr(err, "reason", err)
            raise ServiceError(None, f"service {self.url}: no answer ({reason})") from None

    def health(self) -> dict:
        """``{"status": "ok", "images": N}``."""
        return self._request("/health")

    def stats(self) -> dict:
        """Images, model, index and latency percentiles."""
        return self._request("/stats")

    def query(self, images: Sequence[Image], top_k: int = 5, rerank: str | None = None) -> dict:
        """Top-``top_k`` matches of each image, as ``mrnetvlad map query`` writes them; ``rerank``
        (``"patches[:KEY=VALUE,...]"``, a map built with ``--patches``) as its ``--rerank``."""
        fields = {"top_k": str(int(top_k)), **({"rerank": rerank} if rerank else {})}
        body, kind = encode_multipart(images, fields)
        return self._request("/query", body, kind)

    def add(self, images: Sequence[Image], metadata: Sequence[dict] | None = None) -> dict:
        """Add images to the map (``metadata``: one dict per image, ``name`` overrides the file's;
        a file given by a relative path is named by it, ``seq2/0001.jpg``, an absolute one by its file name)."""
        fields = {} if metadata is None else {"metadata": json.dumps(list(metadata))}
        body, kind = encode_multipart(images, fields)
        return self._request("/add", body, kind)

    def set_metadata(self, records: Sequence[dict]) -> dict:
        """Change the metadata of images in the map: one dict per image, its ``name`` and the
        fields to set (None clears one; fields not given stay). All or none."""
        body, kind = encode_multipart([], {"metadata": json.dumps(list(records))})
        return self._request("/metadata", body, kind)
