"""Inline Meshcat views for notebooks."""

from __future__ import annotations

import html as _html


def meshcat_iframe(page: str, height: int = 480):
    """An IPython HTML object showing a Meshcat ``StaticHtml()`` page in an iframe."""
    from IPython.display import HTML

    return HTML(f'<iframe srcdoc="{_html.escape(page, quote=True)}" style="width: 100%; height: {height}px; '
                f'border: none"></iframe>')
