"""Acting: the episode loop (Algorithm 1), the policy, the outbox and weights inbox, and the
actor service."""
