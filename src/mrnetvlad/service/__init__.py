"""The place-recognition service: a FastAPI app over one map (``mrnetvlad serve MAP``).

``GET /health``, ``POST /query`` (multipart ``images``, form ``top_k``), ``POST /add``
(``images`` plus optional ``metadata`` JSON), ``GET /stats``, ``GET /`` (a page: drop an image,
see its matches), OpenAPI docs at ``/docs``. Bad requests are HTTP 4xx with a JSON body
``{"error": ..., "field": ...}``. Needs the ``service`` extra (fastapi, uvicorn, python-multipart).
"""

from mrnetvlad.service.app import ServiceSettings, create_app

__all__ = ["ServiceSettings", "create_app"]
