"""The reporter: incident timelines in the terminal, JSON and self-contained HTML reports."""
