"""Medians of the timing rounds the peer script collects: the JSON documents on stdin (one after
another, as the clients print them), summarised for one comparison.

  round_medians.py clients   our client against the Python openpi-client, same server
  round_medians.py tls       our client over ws against wss with an API key
"""
import json
import statistics
import sys


def documents(text):
    """Every JSON document of a concatenated stream."""
    decoder, docs, i = json.JSONDecoder(), [], 0
    while i < len(text):
        if text[i].isspace():
            i += 1
            continue
        doc, i = decoder.raw_decode(text, i)
        docs.append(doc)
    return docs


def clients(docs):
    py = [t for d in docs if "python_openpi_client_round_trip_ms" in d
          for t in d["python_openpi_client_round_trip_ms"]["samples"]]
    ours = [t for d in docs if "inference" in d for t in d["inference"]["round_trip_ms"]["samples"]]
    return {"samples_each": len(ours),
            "usvla_client_median_ms": round(statistics.median(ours), 3),
            "python_openpi_client_median_ms": round(statistics.median(py), 3),
            "python_over_usvla_ratio": round(statistics.median(py) / statistics.median(ours), 2)}


def tls(docs):
    def stats(scheme):
        runs = [d for d in docs if d["url"].startswith(scheme + "://")]
        return {"connect_ms_median": round(statistics.median(d["handshake"]["connect_ms"] for d in runs), 3),
                "round_trip_ms_median": round(statistics.median(
                    t for d in runs for t in d["inference"]["round_trip_ms"]["samples"]), 3)}
    return {"ws": stats("ws"), "wss_with_api_key": stats("wss")}


if __name__ == "__main__":
    summary = {"clients": clients, "tls": tls}[sys.argv[1]]
    print(json.dumps(summary(documents(sys.stdin.read()))))
