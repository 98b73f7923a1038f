"""The parcal HTTP service: FastAPI app, persistence and the versioned model registry.

One folder per domain (robots, sessions, jobs, versions, auth, audit, ops,
compute), each with ``models.py`` (SQLAlchemy tables), ``service.py`` (domain
logic, no HTTP) and ``views.py`` (thin routes). Build the app with
:func:`service.app.create_app`.
"""
