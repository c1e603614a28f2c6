"""Real exoskeleton drives behind the ExoDevice protocol."""
