"""`make demo` (`python -m sam3d.demo`) and the bundled sample it runs on (`sam3d.demo.sample`)."""
