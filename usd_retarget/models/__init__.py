"""The models: the COM model's momentum problem, the articulated model and its skeleton, the ground's terms."""
