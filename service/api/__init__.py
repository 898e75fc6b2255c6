"""HTTP routers of the fabloop API (``/api/v1``) and ``/health``."""
