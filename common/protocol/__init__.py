"""What the services say to each other, as data and rules (no Zenoh here): the typed messages
(``messages``), every key expression and the ``TOPOLOGY`` table of who publishes and who reads each
(``keys``), the access-control list drawn from it (``acl``), checks on who sent a message and whether it
fits the run (``provenance``), reliable chunk delivery (``delivery``) and the policy / potential weights
(``weights``)."""
