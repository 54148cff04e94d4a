"""planning: frontiers, candidate actions and the Renyi reward."""
