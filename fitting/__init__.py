"""fitting: recover E', E'', G', G'', k_p from measured rebounds (the inverse problem)."""
