"""The oracle: answers preference queries, with a scripted teacher or (later) a person."""
