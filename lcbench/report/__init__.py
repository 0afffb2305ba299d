"""Reading lcbench runs back from MLflow: tables, bootstrap statistics, figures, one HTML page.

`lcbench.report.build.build_report(ReportConfig(...))` is the whole stage; the modules are
split by concern so each can be tested on its own (bootstrap on known data, tables on a small
MLflow store).
"""
