"""The paper's reproduction (Tables 2-5, Figure 1): an application on top of ``weathergen``
and ``enhance``, outside the library (``enhance`` never imports it).

- ``paper.scales``: smoke / cpu / full, one definition per scale for every table;
- ``paper.data``: the datasets of a scale and their synthesis;
- ``paper.runner``: ``run(table, scale, out, ...)``, the time budget and cached jobs;
- ``paper.tables``: the one writer (``NAME.md``, ``.json``, ``.csv``, figures as PNG);
- ``paper.table2`` (Table 2, Figure 1), ``paper.tasks`` (Tables 3 and 5), ``paper.cost``
  (Table 4);
- ``paper.cli``: the ``enhance reproduce`` click group (``python -m paper``).
"""
