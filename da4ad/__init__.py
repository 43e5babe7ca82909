"""da4ad-fusion: centimetre-level car localization, an IMU error-state Kalman filter fused with
DA4AD learned visual localization. Subpackages: io, sim, visual_meas, fusion; this package holds
the app layer (CLI, replay pipeline)."""

__version__ = "0.1.0"
