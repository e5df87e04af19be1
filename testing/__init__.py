"""Contract test classes and honest fakes for plugin authors and for hevo's own tests."""
