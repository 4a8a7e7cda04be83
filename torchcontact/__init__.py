"""torchcontact."""
