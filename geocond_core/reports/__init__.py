"""Report writers: one folder per report with ``report.md`` (title, the "Regenerate with" command,
tables), ``metrics.json`` (the result without its private ``_`` keys) and PNG figures, all through
:mod:`geocond_core.reports.writer`. Top layer of the core: nothing but the CLI imports it."""
