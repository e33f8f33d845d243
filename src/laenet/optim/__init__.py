"""The per-session resources (paper §IV): ARPO's resolutions and powers (Algorithm 1, Proposition 1) and its
exact certifier, path-aware ARPO, the resources of a method at its start pose or along its path, and the
association of users to the UAVs of a fleet."""
