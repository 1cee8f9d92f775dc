"""The dashboard's static files (HTML, CSS, ES modules), shipped inside the package.

This folder is ``exotune.frontend``; the file only makes it a regular package, so that an
installed wheel and an editable install both find it with ``importlib.resources``.
"""
