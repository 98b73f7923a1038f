"""The operator console: server-rendered pages at ``/`` and the offline API docs.

See docs/console.md. The console is a client of the domain services (robots, jobs,
versions, deployments): it calls their public functions, and owns only its sign-in
sessions (:mod:`service.console.models`).
"""
