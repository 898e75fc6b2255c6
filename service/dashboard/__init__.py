"""The web dashboard: sign-in sessions, campaign pages, live data, staff actions, gait images, Table I.

Layout: ``routes`` (HTML pages, the polled data JSON, staff actions, static files; cookie sessions),
``api`` (``/api/v1`` routes for gait images and cross-evaluations, bearer tokens), ``sessions`` (cookie
sessions and CSRF), ``viewmodel`` (the page's data from one query per level), ``gp_slices`` (Fig. 4
slices of the morphology GP, cached per campaign state), ``actions`` (form input → the service's use
cases), ``attachments`` (gait images and cross-evaluations), ``security`` (CSP and friends).
Like the rest of ``service`` it imports only ``service.*`` and ``optimizer``.
"""
