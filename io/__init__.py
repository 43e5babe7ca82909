"""da4ad.io: the bottom layer. Typed records, config loading, and MCAP/TUM serialization.

Imports neither ``da4ad.fusion`` nor ``da4ad.visual_meas``: both of those import from here.
"""
