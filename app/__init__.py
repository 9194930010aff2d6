"""The e4p HTTP service: settings, database, models, routers, storage, auth."""
