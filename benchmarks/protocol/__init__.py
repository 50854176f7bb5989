"""The benchmark protocol: tasks (:mod:`.tasks`), methods (:mod:`.methods`), datasets, statistics."""
