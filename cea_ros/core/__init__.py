"""The CEA algorithm: pure Python + torch. Imports no rclpy and nothing else of this project.

The core reads no environment variables, picks no device by itself and writes no files.
"""
