"""HTML pages (Jinja2 templates in /templates, assets in /static)."""
