"""Which sub-map a query belongs to."""
