"""The asyncio daemon (``avatar-server serve``): sources -> solve loop -> websocket clients.

Pure modules (no event loop, no sockets, no clock): ``config`` (TOML -> frozen
config), ``scene`` (avatars, newest samples, one batched solve), ``metrics``
(counters and Prometheus text). Thin asyncio layers around them: ``sources``
(real-time replay), ``loop`` (the solve loop), ``broadcast`` (per-client send
tasks with newest-frame slots), ``http`` (/healthz, /metrics), ``recorder``
(recording while serving), ``codec`` (the daemon's use of ``avatar_server.wire``)
and ``server`` (wiring, signals, pid file, graceful stop, SIGHUP reload).
"""
