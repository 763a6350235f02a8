"""Routers: parse, call a domain function (``service.jobs``) or a store, return a response model."""
