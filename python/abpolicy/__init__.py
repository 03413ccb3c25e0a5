"""ABPolicy Python package (placeholder until the package's own __init__ lands; see abpolicy.client)."""
