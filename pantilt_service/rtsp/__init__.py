"""The RTSP door: H.264 over RTP for NVRs (docs/video.md)."""
