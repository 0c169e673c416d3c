"""`skyloc fly`: learn while GPS is good, localise on vision when it is lost, tell the autopilot."""
