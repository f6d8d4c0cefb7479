"""Generated from proto/seeq/v1/critic.proto by clients/python/gen_stubs.py. Do not edit."""
