"""MuJoCo simulation of an exoskeleton and the patient inside it (implements ExoDevice)."""
