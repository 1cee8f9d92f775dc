"""Plotly figures of trials, subjects and tuning jobs, as JSON for ``Plotly.newPlot``.

Each service function gathers its data through the other services and the core, then a
builder (``*_figure``, plain data or core objects in, no database) lays out the figure.
Every figure is ``{"data": [...], "layout": {...}}`` of plain JSON values: arrays are
passed to plotly as lists (plotly would encode numpy arrays as base64 ``bdata``) and the
result goes through :func:`~exotune.server.serialization.jsonable`, so nan is ``null``.
One palette colours the four modes in every figure; a transition takes the colour of
its non-walk mode.
"""

from .common import MODE_COLOURS

__all__ = ["MODE_COLOURS"]
