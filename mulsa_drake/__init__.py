"""mulsa_drake: the MulSA study (See, Hear, and Feel, CoRL 2022) rebuilt in Drake."""

__version__ = "0.1.0"
