"""`gspl up`: launch, supervise, scale and watch the processes of one distributed run."""
