"""Figures, tables and the HTML report of ``mvgnerf compare``; reads results, runs no stage."""
