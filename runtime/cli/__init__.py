"""The command line: typer commands only; each reaches into run/, study/ or artefacts/ for the
work (`app.py` holds `zenpref run` and registers the rest)."""
