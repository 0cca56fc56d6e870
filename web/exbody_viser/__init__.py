"""exbody session viewer for the browser, built on viser: ``python -m web.exbody_viser``."""
