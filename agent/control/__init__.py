"""Control: the cost-map controller (thesis 4.1-4.3), the route around no-fly zones, the safety layer."""
