"""Pictures of priors, change maps and updated maps."""
