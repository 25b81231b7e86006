"""whonet-bench: throughput, latency, CPU, memory and model-step figures."""
