"""Browser-facing apps of exbody (the viser viewer in `exbody_viser`)."""
