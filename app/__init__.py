"""The IVF-AStereo explorer: Gradio page (server), handlers, session cache, viser view, bundled samples."""
