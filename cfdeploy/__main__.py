from cfdeploy.cli import entry

entry()
