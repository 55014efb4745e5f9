"""Pictures for people: contact sheets of samples."""
