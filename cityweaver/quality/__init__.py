"""Quality: BMQI and the LoD2.0 validator."""
