"""The three VLM stages. Each turns episodes (+ earlier labels) into requests, and answers into labels."""
