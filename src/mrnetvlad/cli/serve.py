"""``mrnetvlad serve MAP [--host 127.0.0.1] [--port 8000]``: the place-recognition service."""

from __future__ import annotations

import socket
from pathlib import Path

from mrnetvlad.models.precision import PRECISIONS


def register(sub) -> None:
    p = sub.add_parser("serve", help="serve a map over HTTP (FastAPI + uvicorn; docs at /docs)",
                       description="Loads the map and its model once and answers GET /health, POST /query, "
                       "POST /add, POST /metadata, GET /stats, GET /image/NAME and the page at GET /. Needs the 'service' extra.")
    p.add_argument("map", type=Path, help="the map directory")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=int, default=8000, help="TCP port")
    p.add_argument("--max-upload-mb", type=float, default=20.0, help="largest request body accepted (413 above it)")
    p.add_argument("--max-top-k", type=int, default=100, help="largest top_k a query may ask for")
    p.add_argument("--max-rerank-k", type=int, default=100, help="most candidates a query may re-rank by patches "
                   "(form field rerank=patches:k=...; a map built with --patches)")
    p.add_argument("--image-root", type=Path, default=None, help="folder of the map's images for thumbnails "
                   "(default: the folder the map was built from)")
    p.add_argument("--batch-size", type=int, default=8, help="images per forward pass")
    p.add_argument("--precision", choices=list(PRECISIONS), default=None,
                   help="encoder arithmetic for query and added images (default: the map's own)")
    p.set_defaults(func=run)


def run(args) -> int:
    from mrnetvlad.errors import MRNetVLADError

    try:
        import uvicorn

        from mrnetvlad.service import ServiceSettings, create_app
    except ImportError as err:
        raise MRNetVLADError(f"serve: needs the service extra ({err.name} missing): pip install 'mrnetvlad[service]'") from None
    from mrnetvlad.maps import open_map

    if args.max_upload_mb <= 0:
        raise MRNetVLADError(f"--max-upload-mb: expected > 0, got {args.max_upload_mb}")
    for flag, value in (("--max-top-k", args.max_top_k), ("--max-rerank-k", args.max_rerank_k),
                        ("--batch-size", args.batch_size)):
        if value < 1:  # refused at start, not as a failing request later
            raise MRNetVLADError(f"{flag}: expected >= 1, got {value}")
    if args.image_root is not None and not Path(args.image_root).is_dir():
        raise MRNetVLADError(f"--image-root {args.image_root}: not a folder (the map's images, for thumbnails)")
    socks = listening_sockets(args.host, args.port)  # before the map loads: a port in use is said at once
    m = open_map(args.map, precision=args.precision)
    settings = ServiceSettings(max_upload_bytes=int(args.max_upload_mb * 1024 * 1024), max_top_k=args.max_top_k,
                               max_rerank_k=args.max_rerank_k,
                               image_root=str(args.image_root) if args.image_root else None, batch_size=args.batch_size)
    app = create_app(m, settings)
    print(f"serving map {args.map} ({m.count} images) on http://{args.host}:{args.port} (API docs at /docs)", flush=True)
    uvicorn.Server(uvicorn.Config(app, log_level="warning")).run(sockets=socks)
    return 0


def listening_sockets(host: str, port: int) -> list[socket.socket]:
    """Sockets bound to every address ``host`` names (``localhost``: 127.0.0.1 and ::1, as
    uvicorn binds them) for uvicorn to serve on; one line for a port out of range (an
    OverflowError traceback) or in use (said after "serving ...", then exit 3)."""
    from mrnetvlad.errors import MRNetVLADError

    if not 1 <= port <= 65535:
        raise MRNetVLADError(f"--port: expected 1..65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as err:
        raise MRNetVLADError(f"--host {host}: not an address to listen on ({err.strerror})") from None
    socks: list[socket.socket] = []
    for family, kind, proto, _, address in dict.fromkeys((i[0], i[1], i[2], None, i[4]) for i in infos):
        sock = socket.socket(family, kind, proto)
        socks.append(sock)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if family == socket.AF_INET6 and len(infos) > 1:  # ::1 beside 127.0.0.1: each its own
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
        try:
            sock.bind(address)
            sock.listen(2048)  # held from now: a second serve on the port is refused, not both bound
        except OSError as err:
            for s in socks:
                s.close()
            raise MRNetVLADError(f"--port {port}: cannot listen on {address[0]}:{port} ({err.strerror})") from None
        sock.set_inheritable(True)
    return socks
