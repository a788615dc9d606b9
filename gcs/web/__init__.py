"""The live operator view in the browser, served by the daemon itself (aiohttp).

``gcs serve --http HOST:PORT`` (and ``gcs demo --http``) run :class:`gcs.web.server.WebView`
as a task of the service's task group: one page (static HTML, JS, CSS shipped in
``gcs/web/static``; no build step, no CDN) and its live data as server-sent events,
read from :meth:`gcs.service.service.FormationService.status` (the MQTT bridge's
interface), decimated on the server (:mod:`gcs.web.frames`). Operator actions (mission
upload, HOLD all, resume) need a bearer token (:mod:`gcs.web.auth`). docs/web.md.
"""
