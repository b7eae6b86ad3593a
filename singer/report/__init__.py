"""The run's report: the paper's tables (tables), figures (figures) and report.md (markdown)."""
