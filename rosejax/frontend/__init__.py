"""The front end: optical flow, PnP, the keyframe pseudo-depth filter, motion masks."""
