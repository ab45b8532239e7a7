"""I/O adapters behind the core ports: the dVRK over DDS, camera sources, recordings."""
