"""The replay editor (``lfh annotate``): model, view, text renderer, replay sink, live refit."""
