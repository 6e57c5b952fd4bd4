"""A Viser web app for scrubbing episodes and correcting stage labels."""
