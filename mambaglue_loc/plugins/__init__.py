"""Adapters that put our matchers inside other toolboxes (hloc: `mambaglue_loc.plugins.hloc`)."""
