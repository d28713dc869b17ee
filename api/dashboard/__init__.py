"""The results dashboard, served by the api under /dashboard: HTML pages from Jinja2 templates (routes.py), the
reads they need in a constant number of queries (queries.py), plots and floor-plan maps as plain data
(plots.py, episode_map.py), and the few static scripts of the interactive parts (static/)."""

from api.dashboard.routes import router

__all__ = ["router"]
