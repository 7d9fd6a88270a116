"""Fast-time simulation (issue 27): every drone of a traffic flown at once, on a virtual clock."""
