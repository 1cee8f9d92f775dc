"""The per-subject clinical report: one self-contained HTML document, printed to PDF.

``build.build_report`` gathers the data from the services and fills the Jinja2 template
(inline CSS and SVG, no scripts, no outside requests); ``pdf.html_to_pdf`` prints it with
headless Chromium. docs/report.md says where each number comes from.
"""
