"""One module per dataset family (discovery rule + decoder); each registers itself on import."""
