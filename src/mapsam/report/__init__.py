"""What a run or an experiment found, as tables, plots and panels in one HTML page."""
