"""Studies on saved missions: re-scoring decisions at other alphas and reward variants."""
