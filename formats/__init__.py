"""Recording readers and writers: the TEDAS-like export (``.tdx``) and MCAP archives."""
