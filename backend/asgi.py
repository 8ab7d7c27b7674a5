"""ASGI entry point for production servers: ``uvicorn backend.asgi:app --workers N``.

Run ``crowdgrasp db upgrade`` once before starting; ``crowdgrasp serve`` does that by itself.
"""

from backend.main import create_app

app = create_app()
