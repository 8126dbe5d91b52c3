"""Seeing a flight: the Rerun view (live, web, file) and matplotlib renders of a world."""
