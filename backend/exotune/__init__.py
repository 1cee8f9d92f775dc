"""exotune: personalized locomotion-transition detection for lower-limb exoskeletons."""

__version__ = "0.1.0"
