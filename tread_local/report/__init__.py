"""`tread report`: a static HTML report of a run (one folder, opens from disk with file://).

- build: the report folder (overview, one page per episode, plots, eval.json), staged and renamed
- media: film-strip stills and per-segment H.264 previews, decoded through the source reader
- plots: the overview's matplotlib plots (SVG)
- templates/: the Jinja2 HTML templates, stylesheet and script (package data, inlined into pages)
"""
